"""The command line's front door: --version, a fast --help listing every subcommand, and a
trainer command without a recipe pointing at its help."""

from __future__ import annotations

import subprocess
import sys

from recipes.cli import COMMANDS, main, version


def test_version_is_the_installed_distributions(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"kalmanbench {version()}"
    assert version()[0].isdigit()


def test_help_lists_every_subcommand_without_importing_lightning():
    code = ("import sys; from recipes.cli import main; main(['--help']); "
            "print('LIGHTNING' if any(m.startswith('lightning') for m in sys.modules) else 'NO-LIGHTNING')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().endswith("NO-LIGHTNING")
    for name, text in COMMANDS.items():
        assert f"  {name}" in out and text in out


def test_a_trainer_command_without_a_recipe_points_at_its_help(capsys):
    assert main(["fit"]) == 2
    assert "kalmanbench fit --help" in capsys.readouterr().err


def test_a_study_folder_made_with_another_seed_is_refused(tmp_path, capsys):
    from datamodules.simulate import simulate_dataset
    from recipes.study import main as study_main

    simulate_dataset(tmp_path / "S" / "seed_0" / "raw", preset="smoke", seed=1)  # data seed 0's folder, made with seed 1
    assert study_main(["--preset", "smoke", "--seed", "0", "--seeds", "1", "--out", str(tmp_path / "S"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "seed 1" in err and "seed 0" in err and "another --out" in err
    assert not (tmp_path / "S" / "report.md").exists() and not list((tmp_path / "S").rglob("clusters*"))


def test_data_commands_show_progress_with_totals_and_wall_time(tmp_path, capsys):
    assert main(["data", "simulate", str(tmp_path / "raw"), "--preset", "smoke"]) == 0
    captured = capsys.readouterr()
    assert "simulating" in captured.err and "6/6" in captured.err  # smoke: 2 train, 1 validation, 1 test, 2 drives
    assert "start-up included" in captured.out
    assert main(["data", "convert", str(tmp_path / "raw"), str(tmp_path / "c"), "--window", "20"]) == 0
    captured = capsys.readouterr()
    assert "converting" in captured.err and "6/6" in captured.err
    assert "start-up included" in captured.out


def test_an_output_path_under_a_regular_file_is_one_line_naming_it(tmp_path, capsys):
    (tmp_path / "file").write_text("not a folder")
    assert main(["data", "simulate", str(tmp_path / "file" / "raw"), "--preset", "smoke", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err and str(tmp_path / "file") in err and "Traceback" not in err
    assert (tmp_path / "file").read_text() == "not a folder"  # nothing lost


def test_a_genuine_bug_keeps_its_traceback(monkeypatch):
    import pytest

    import recipes.cli

    def bug(*args, **kwargs):
        raise TypeError("a bug, not a user's mistake")

    monkeypatch.setattr(recipes.cli, "trainer_cli", bug)
    with pytest.raises(TypeError, match="a bug"):
        main(["test", "--config", "whatever.yaml"])


def test_the_debug_switch_shows_a_user_errors_traceback(tmp_path, monkeypatch):
    import pytest

    (tmp_path / "file").write_text("x")
    monkeypatch.setenv("KALMANBENCH_DEBUG", "1")
    with pytest.raises(OSError):
        main(["data", "simulate", str(tmp_path / "file" / "raw"), "--preset", "smoke", "--no-progress"])


HEAVY = ("torch", "lightning", "torchrl", "tensordict", "matplotlib", "tensorboard", "jsonargparse")


def test_a_trainer_commands_help_is_kept_and_then_printed_without_importing_lightning(tmp_path, monkeypatch, capsys):
    """`kalmanbench fit --help` is LightningCLI's (Lightning and torch imported for it); the next
    one prints the kept text, identical, without importing any of them."""
    import os

    import pytest

    monkeypatch.setenv("KALMANBENCH_CACHE", str(tmp_path))
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit) as done:
        main(["fit", "--help"])
    assert done.value.code == 0
    fresh = capsys.readouterr().out
    assert "--trainer.max_epochs" in fresh and "--model.estimator" in fresh and "--ckpt_path" in fresh
    kept = list((tmp_path / "help").glob("fit-*.txt"))
    assert len(kept) == 1 and kept[0].read_text() == fresh
    code = ("import sys; from recipes.cli import main; code = main(['fit', '--help']); "
            f"print('HEAVY', sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})), code)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ))
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout == fresh + "HEAVY [] 0\n"


def test_kept_help_is_only_for_the_bare_help_and_only_while_nothing_it_depends_on_changed(tmp_path, monkeypatch,
                                                                                         capsys):
    from pathlib import Path

    import pytest

    import recipes.cli
    from recipes.cli import help_cache_file

    monkeypatch.setenv("KALMANBENCH_CACHE", str(tmp_path))
    monkeypatch.setenv("COLUMNS", "100")
    kept = help_cache_file("fit")
    kept.parent.mkdir(parents=True)
    kept.write_text("KEPT HELP\n")
    assert main(["fit", "-h"]) == 0 and capsys.readouterr().out == "KEPT HELP\n"
    # With a recipe (whose classes can add to the help): LightningCLI's, never the kept text.
    configs = Path(recipes.cli.__file__).parent / "configs"
    with pytest.raises(SystemExit):
        main(["fit", "--config", str(configs / "kf.yaml"), "--help"])
    out = capsys.readouterr().out
    assert "KEPT HELP" not in out and "--trainer.max_epochs" in out
    # Another command, terminal width, setting or source file: another kept file.
    assert help_cache_file("test") != kept
    monkeypatch.setenv("COLUMNS", "120")
    assert help_cache_file("fit") != kept
    monkeypatch.setenv("COLUMNS", "100")
    monkeypatch.setenv("JSONARGPARSE_DEFAULT_ENV", "true")
    assert help_cache_file("fit") != kept
    monkeypatch.delenv("JSONARGPARSE_DEFAULT_ENV")
    source = tmp_path / "project" / "recipes" / "task.py"
    source.parent.mkdir(parents=True)
    source.write_text("x = 1\n")
    monkeypatch.setattr(recipes.cli, "PROJECT_ROOT", tmp_path / "project")
    before = help_cache_file("fit")
    source.write_text("x = 22\n")
    assert help_cache_file("fit") != before
