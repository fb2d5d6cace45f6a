"""Checkpoints and resume from the command line: ``last.ckpt`` is always the newest, a
checkpoint is written whole or not at all, and a file, an estimator class or a hyper-parameter
that does not fit the run is one line naming it."""

from __future__ import annotations

import errno
import io
import os
import shutil
from pathlib import Path

import pytest
import torch

from recipes.checkpoints import AtomicCheckpointIO
from recipes.cli import main

CONFIGS = Path(__file__).resolve().parents[2] / "recipes" / "configs"
QUIET = ["--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false"]


def _fit(data, root, *extra):
    """KalmanNet on the smoke clusters, 2 training batches and 1 validation batch an epoch."""
    return main(["fit", "--config", str(CONFIGS / "kalmannet.yaml"), f"--data.path={data}", "--trainer.logger=false",
                 "--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1", "--trainer.num_sanity_val_steps=0",
                 f"--trainer.default_root_dir={root}", *extra, *QUIET])


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    return lines[0]


@pytest.fixture(scope="module")
def trained(smoke_clusters, tmp_path_factory):
    """One epoch of KalmanNet (2 steps): its folder, holding ``checkpoints/last.ckpt``. Read only."""
    path, _ = smoke_clusters
    folder = tmp_path_factory.mktemp("trained")
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        assert _fit(path, folder / "run", "--trainer.max_epochs=1") == 0
    finally:
        os.chdir(cwd)
    return folder / "run"


def _lasts(folder: Path) -> list[str]:
    return sorted(p.name for p in (folder / "checkpoints").glob("last*.ckpt"))


def test_last_ckpt_is_the_newest_whatever_the_folder_is_called(smoke_clusters, in_tmp):
    """Resumed with the run's folder relative where the first run had it absolute (and back),
    and a new run into the same folder: one last.ckpt, each time the newest; no last-v1.ckpt."""
    path, _ = smoke_clusters
    assert _fit(path, in_tmp / "run", "--trainer.max_epochs=1") == 0
    assert _fit(path, "run", "--trainer.max_epochs=2", "--ckpt_path=run/checkpoints/last.ckpt") == 0
    assert _lasts(in_tmp / "run") == ["last.ckpt"]
    assert torch.load(in_tmp / "run/checkpoints/last.ckpt", weights_only=True)["global_step"] == 4
    assert _fit(path, in_tmp / "run", "--trainer.max_epochs=3", f"--ckpt_path={in_tmp}/run/checkpoints/last.ckpt") == 0
    assert _lasts(in_tmp / "run") == ["last.ckpt"]
    assert torch.load(in_tmp / "run/checkpoints/last.ckpt", weights_only=True)["global_step"] == 6
    # A new run (no --ckpt_path) into the same folder: its last.ckpt replaces the earlier run's.
    assert _fit(path, "run", "--trainer.max_epochs=1") == 0
    assert _lasts(in_tmp / "run") == ["last.ckpt"]
    assert torch.load(in_tmp / "run/checkpoints/last.ckpt", weights_only=True)["global_step"] == 2


def _failing_half_way(monkeypatch):
    """torch.save writes half the checkpoint, then the disk is full."""
    real_save = torch.save

    def full_disk(obj, file, *args, **kwargs):
        buffer = io.BytesIO()
        real_save(obj, buffer, *args, **kwargs)
        data = buffer.getvalue()
        if hasattr(file, "write"):
            file.write(data[: len(data) // 2])
        else:
            Path(file).write_bytes(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(torch, "save", full_disk)


def test_a_checkpoint_is_written_beside_its_name_synced_then_renamed(tmp_path, monkeypatch):
    plugin, final = AtomicCheckpointIO(), tmp_path / "checkpoints" / "last.ckpt"
    plugin.save_checkpoint({"state_dict": {"w": torch.zeros(3)}, "step": 1}, final)
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", os.fstat(fd).st_ino)), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda src, dst: (events.append(("replace", str(src), str(dst), os.stat(src).st_ino)),
                                                         real_replace(src, dst))[1])
    plugin.save_checkpoint({"state_dict": {"w": torch.ones(3)}, "step": 2}, final)
    replaces = [e for e in events if e[0] == "replace"]
    assert len(replaces) == 1 and replaces[0][2] == str(final)
    temporary = replaces[0][1]
    assert Path(temporary).parent == final.parent and temporary != str(final)  # same folder: a rename, not a copy
    assert ("fsync", replaces[0][3]) in events[: events.index(replaces[0])]  # the data on disk before the name
    assert plugin.load_checkpoint(final)["step"] == 2


def test_a_full_disk_while_checkpointing_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    plugin, final = AtomicCheckpointIO(), tmp_path / "last.ckpt"
    plugin.save_checkpoint({"state_dict": {"w": torch.zeros(1000)}, "step": 1}, final)
    before = final.read_bytes()
    _failing_half_way(monkeypatch)
    with pytest.raises(OSError) as failure:
        plugin.save_checkpoint({"state_dict": {"w": torch.ones(1000)}, "step": 2}, final)
    assert failure.value.errno == errno.ENOSPC and str(final) in str(failure.value)
    assert final.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]  # no partial file left


def test_a_full_disk_while_fit_checkpoints_is_one_line_and_loses_nothing(smoke_clusters, trained, in_tmp, monkeypatch,
                                                                          capsys):
    path, _ = smoke_clusters
    shutil.copytree(trained, in_tmp / "run")
    before = {p.name: p.read_bytes() for p in (in_tmp / "run/checkpoints").iterdir()}
    _failing_half_way(monkeypatch)
    capsys.readouterr()
    assert _fit(path, "run", "--trainer.max_epochs=2", "--ckpt_path=run/checkpoints/last.ckpt") == 1
    line = _one_line_error(capsys)
    assert "No space left on device" in line and os.path.realpath(in_tmp / "run" / "checkpoints") in line
    assert ".ckpt" in line
    assert {p.name: p.read_bytes() for p in (in_tmp / "run/checkpoints").iterdir()} == before


@pytest.mark.parametrize("kind", ["truncated", "text", "bare state dict"])
def test_resuming_from_a_file_that_is_not_a_checkpoint_names_it(smoke_clusters, trained, in_tmp, capsys, kind):
    path, _ = smoke_clusters
    good = (trained / "checkpoints/last.ckpt").read_bytes()
    bad = in_tmp / "bad.ckpt"
    if kind == "truncated":
        bad.write_bytes(good[: len(good) // 2])
    elif kind == "text":
        bad.write_text("epoch: 3\n")
    else:
        torch.save(torch.load(trained / "checkpoints/last.ckpt", weights_only=True)["state_dict"], bad)
    capsys.readouterr()
    assert _fit(path, "run", "--trainer.max_epochs=2", f"--ckpt_path={bad}") == 1
    line = _one_line_error(capsys)
    assert str(bad) in line
    assert ("is not a Lightning checkpoint" if kind == "bare state dict" else "is not a readable checkpoint") in line


def test_a_checkpoint_of_another_estimator_is_refused_naming_both(smoke_clusters, trained, in_tmp, capsys):
    path, _ = smoke_clusters
    ckpt = trained / "checkpoints/last.ckpt"
    test = ["test", "--config", str(CONFIGS / "imm.yaml"), f"--data.path={path}", "--trainer.logger=false", *QUIET]
    capsys.readouterr()
    assert main([*test, f"--ckpt_path={ckpt}"]) == 1
    line = _one_line_error(capsys)
    assert str(ckpt) in line and "estimators.kalmannet.KalmanNet" in line and "estimators.imm.IMM" in line
    # A checkpoint that does not say its class (written before it was recorded): its weights do not fit.
    checkpoint = torch.load(ckpt, weights_only=True)
    del checkpoint["hyper_parameters"]["estimator_class"]
    torch.save(checkpoint, in_tmp / "unlabelled.ckpt")
    assert main([*test, f"--ckpt_path={in_tmp / 'unlabelled.ckpt'}"]) == 1
    line = _one_line_error(capsys)
    assert str(in_tmp / "unlabelled.ckpt") in line and "does not fit" in line and "estimators.imm.IMM" in line


def test_a_resume_with_other_hyperparameters_is_refused_naming_each(smoke_clusters, trained, in_tmp, capsys):
    path, _ = smoke_clusters
    ckpt = trained / "checkpoints/last.ckpt"
    before = ckpt.read_bytes()
    capsys.readouterr()
    assert _fit(path, "run", "--trainer.max_epochs=2", f"--ckpt_path={ckpt}", "--model.learning_rate=0.5",
                "--model.max_grad_norm=2.0") == 1
    line = _one_line_error(capsys)
    assert str(ckpt) in line and "learning_rate 0.001 -> 0.5" in line and "max_grad_norm 1.0 -> 2.0" in line
    assert "weight_decay" not in line  # only what changed
    assert ckpt.read_bytes() == before and not (in_tmp / "run").exists()  # nothing trained, nothing written
    # Evaluating a checkpoint trains nothing: its learning rate is no matter there.
    assert main(["validate", "--config", str(CONFIGS / "kalmannet.yaml"), f"--data.path={path}", "--trainer.logger=false",
                 "--trainer.limit_val_batches=1", f"--ckpt_path={ckpt}", "--model.learning_rate=0.5", *QUIET]) == 0


def test_the_studys_trainer_writes_checkpoints_atomically(tmp_path):
    from recipes.study import _trainer

    trainer, _ = _trainer(tmp_path, "KalmanNet (centre targets)", epochs=1, patience=1, progress=False)
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)
