"""`kalmanbench fit|test|predict` on tiny data, resume, and recipe mistakes caught before training."""

import math
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from recipes.cli import main

CONFIGS = Path(__file__).resolve().parents[2] / "recipes" / "configs"
QUIET = ["--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false"]


def _run(*argv):
    return main(list(argv) + QUIET)


def test_fit_kalmannet_fast_dev_run(smoke_clusters, in_tmp):
    path, _ = smoke_clusters
    assert _run("fit", "--config", str(CONFIGS / "kalmannet.yaml"), f"--data.path={path}", "--trainer.fast_dev_run=true") == 0


def test_test_imm_writes_metrics(smoke_clusters, in_tmp, capsys):
    path, _ = smoke_clusters
    assert _run("test", "--config", str(CONFIGS / "imm.yaml"), f"--data.path={path}") == 0
    metrics = list(in_tmp.glob("runs/imm/version_*/metrics.csv"))
    assert metrics, "CSV logger wrote nothing"
    text = metrics[0].read_text()
    for split in ("test", "eight", "follow"):  # the held-out split by default, not validation
        assert f"test/{split}/position_rmse" in text
    assert "test/validation/" not in text
    header, row = text.strip().splitlines()[:2]
    values = dict(zip(header.split(","), row.split(",")))
    assert 0 < float(values["test/eight/position_rmse"]) < 50


def test_predict_writes_parquet(smoke_clusters, in_tmp):
    path, manifest = smoke_clusters
    assert _run("predict", "--config", str(CONFIGS / "kf.yaml"), f"--data.path={path}") == 0
    table = pq.read_table(in_tmp / "runs/kf/predictions/predictions-rank0.parquet")
    assert table.num_rows == manifest["splits"]["validation"]["windows"] * manifest["parameters"]["window"]
    state = table.column("posterior_state").combine_chunks().flatten().to_numpy().reshape(-1, 6)
    assert all(math.isfinite(v) for v in state[:, :2].ravel())
    assert not list((in_tmp / "runs/kf/predictions").glob(".*tmp*"))


def test_resume_continues_the_run(smoke_clusters, in_tmp):
    path, _ = smoke_clusters
    common = ["fit", "--config", str(CONFIGS / "kalmannet.yaml"), f"--data.path={path}", "--trainer.limit_val_batches=1",
              "--trainer.logger=false", "--trainer.callbacks=[]", "--trainer.enable_checkpointing=true",
              "--trainer.default_root_dir=ck"]
    assert _run(*common, "--trainer.max_steps=2") == 0
    first = sorted(in_tmp.glob("ck/checkpoints/*.ckpt"))
    assert first
    state = torch.load(first[-1], weights_only=False)
    assert state["global_step"] == 2
    assert _run(*common, "--trainer.max_steps=4", f"--ckpt_path={first[-1]}") == 0
    resumed = torch.load(sorted(in_tmp.glob("ck/checkpoints/*step=4*.ckpt"))[-1], weights_only=False)
    assert resumed["global_step"] == 4
    # Adam's step counter carried over: 2 steps before, 2 after.
    adam_steps = {float(s["step"]) for s in resumed["optimizer_states"][0]["state"].values()}
    assert adam_steps == {4.0}


def test_unknown_estimator_class(smoke_clusters, in_tmp, capsys):
    path, _ = smoke_clusters
    with pytest.raises(SystemExit) as exit_info:
        _run("test", "--config", str(CONFIGS / "imm.yaml"), f"--data.path={path}", "--model.estimator=estimators.NoSuchFilter")
    assert exit_info.value.code != 0
    assert "NoSuchFilter" in capsys.readouterr().err


def test_missing_dataset_without_generation(in_tmp, capsys):
    code = _run("test", "--config", str(CONFIGS / "imm.yaml"), "--data.path=nothing-here", "--data.generate=false")
    assert code == 1
    err = capsys.readouterr().err
    assert "nothing-here" in err and "generate" in err


def test_a_path_without_a_dataset_is_an_error_not_a_simulation(in_tmp, capsys):
    (in_tmp / "emptydir").mkdir()
    code = _run("test", "--config", str(CONFIGS / "kf.yaml"), "--data.path=emptydir")
    assert code == 1
    err = capsys.readouterr().err
    assert "'emptydir' holds no converted dataset" in err and "kalmanbench data convert" in err
    assert not any((in_tmp / "emptydir").iterdir()) and not (in_tmp / "emptydir-raw").exists()  # nothing written


def test_fit_refuses_an_estimator_with_nothing_to_learn(smoke_clusters, in_tmp, capsys):
    path, _ = smoke_clusters
    assert _run("fit", "--config", str(CONFIGS / "kf.yaml"), f"--data.path={path}", "--trainer.fast_dev_run=true") == 1
    assert "nothing to learn" in capsys.readouterr().err


def test_fit_tunes_a_learnable_kalman_filter(smoke_clusters, in_tmp):
    path, _ = smoke_clusters
    code = _run("fit", "--config", str(CONFIGS / "kf.yaml"), f"--data.path={path}", "--trainer.fast_dev_run=true",
                "--model.estimator.init_args.motion.init_args.learnable=true")
    assert code == 0


def test_fit_tunes_a_kalman_filter_on_its_measurements_alone(smoke_clusters, in_tmp, capsys):
    path, _ = smoke_clusters
    self_supervised = ["--model.loss=estimators.losses.InnovationLoss", "--trainer.fast_dev_run=true", f"--data.path={path}"]
    assert _run("fit", "--config", str(CONFIGS / "kf.yaml"), *self_supervised,
                "--model.estimator.init_args.motion.init_args.learnable=true") == 0
    assert _run("fit", "--config", str(CONFIGS / "kalmannet.yaml"), *self_supervised) == 1
    assert "InnovationLoss: KalmanNet has no predictive density" in capsys.readouterr().err


def test_schema_mismatch_is_named(smoke_clusters, tmp_path, in_tmp, capsys):
    import shutil

    import pyarrow as pa

    path, _ = smoke_clusters
    broken = tmp_path / "broken"
    shutil.copytree(path, broken)
    for file in (broken / "test").glob("*.parquet"):
        table = pq.read_table(file)
        z = table.column("z").combine_chunks().flatten().to_numpy()
        narrow = pa.FixedSizeListArray.from_arrays(pa.array(z.reshape(-1, 16)[:, :12].reshape(-1)), 12)
        pq.write_table(table.set_column(table.schema.get_field_index("z"), "z", narrow), file)
    assert _run("test", "--config", str(CONFIGS / "imm.yaml"), f"--data.path={broken}") == 1
    err = capsys.readouterr().err
    assert "'z'" in err and "test" in err


def test_one_run_logs_to_one_folder_and_prints_one_table(smoke_clusters, in_tmp, capsys):
    path, _ = smoke_clusters
    for _ in range(2):
        assert _run("test", "--config", str(CONFIGS / "imm.yaml"), f"--data.path={path}") == 0
    for version in ("version_0", "version_1"):
        folder = in_tmp / "runs" / "imm" / version
        assert (folder / "metrics.csv").is_file() and list(folder.glob("events.out.tfevents.*")), version
    assert not (in_tmp / "runs" / "imm" / "version_2").exists()
    out = capsys.readouterr().out
    assert out.count("position_rmse") == 2  # one table a run, the splits as columns
    assert "test" in out.splitlines()[[i for i, l in enumerate(out.splitlines()) if l.startswith("metric")][0]]


def test_predictions_carry_their_identity_and_provenance_and_join_the_dataset(smoke_clusters, in_tmp):
    import json

    from datamodules.schema import read_split

    path, manifest = smoke_clusters
    assert _run("predict", "--config", str(CONFIGS / "imm.yaml"), f"--data.path={path}") == 0
    file = next((in_tmp / "runs").glob("**/predictions-rank0.parquet"))
    table = pq.read_table(file)
    assert table.column_names[:6] == ["split", "sequence", "track_id", "window_id", "step", "timestamp"]
    meta = json.loads(table.schema.metadata[b"kalmanbench.provenance"])
    assert meta["estimator_class"] == "estimators.imm.IMM" and "ConstantTurn" in meta["estimator"]
    assert meta["split"] == "validation" and len(meta["manifest_sha256"]) == 64
    from estimators import config
    rebuilt = config.from_config(meta["estimator_config"])  # the recipe's IMM, from the file alone
    assert [type(m).__name__ for m in rebuilt.models] == ["ConstantVelocity", "ConstantAcceleration", "ConstantTurn", "ConstantTurn"]
    assert [m.turn_rate for m in rebuilt.models[2:]] == [0.35, -0.35]
    dataset = read_split(path, "validation", columns=["window_id", "step", "timestamp", "sequence", "track_id"])
    joined = table.select(["window_id", "step", "timestamp", "sequence", "track_id"]).join(
        dataset.rename_columns(["window_id", "step", "ts", "seq", "track"]), keys=["window_id", "step"])
    assert joined.num_rows == table.num_rows == dataset.num_rows
    for mine, theirs in (("timestamp", "ts"), ("sequence", "seq"), ("track_id", "track")):
        assert joined.column(mine).to_pylist() == joined.column(theirs).to_pylist()


def test_the_command_line_runs_without_lightnings_args_warning(smoke_clusters, in_tmp):
    import subprocess
    import sys

    path, _ = smoke_clusters
    done = subprocess.run([sys.executable, "-m", "recipes.cli", "test", "--config", str(CONFIGS / "kf.yaml"),
                           f"--data.path={path}", *QUIET], capture_output=True, text=True, cwd=in_tmp)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "args parameter" not in done.stderr and "position_rmse" in done.stdout


def test_test_an_ekf_on_raw_detections(smoke_clusters, in_tmp):
    """The detections config: a RadarDetection EKF fed data.measurement: detections; the same
    estimator on the Cartesian data is refused before it runs, naming the fix."""
    path, _ = smoke_clusters
    assert _run("test", "--config", str(CONFIGS / "ekf_detections.yaml"), f"--data.path={path}") == 0
    text = next(in_tmp.glob("runs/ekf_detections/version_*/metrics.csv")).read_text()
    assert "position_rmse" in text
    assert _run("test", "--config", str(CONFIGS / "ekf_detections.yaml"), f"--data.path={path}",
                "--data.measurement=cartesian") != 0
