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

    simulate_dataset(tmp_path / "S" / "raw", preset="smoke", seed=1)
    assert study_main(["--preset", "smoke", "--seed", "0", "--out", str(tmp_path / "S"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "seed 1" in err and "seed 0" in err and "another --out" in err
    assert not (tmp_path / "S" / "report.md").exists() and not (tmp_path / "S" / "clusters").exists()


def test_data_commands_show_progress_with_totals_and_wall_time(tmp_path, capsys):
    assert main(["data", "simulate", str(tmp_path / "raw"), "--preset", "smoke"]) == 0
    captured = capsys.readouterr()
    assert "simulating" in captured.err and "5/5" in captured.err
    assert "start-up included" in captured.out
    assert main(["data", "convert", str(tmp_path / "raw"), str(tmp_path / "c"), "--window", "20"]) == 0
    captured = capsys.readouterr()
    assert "converting" in captured.err and "5/5" in captured.err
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
