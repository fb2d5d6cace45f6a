"""``kalmanbench data simulate|convert`` through the console entry point."""

from __future__ import annotations

import json

from datamodules.cli import main
from recipes.cli import main as kalmanbench


def test_simulate_then_convert_through_the_console_entry_point(tmp_path, capsys):
    assert kalmanbench(["data", "simulate", str(tmp_path / "sim"), "--preset", "smoke", "--seed", "3"]) == 0
    assert (tmp_path / "sim" / "data" / "sequences.json").is_file()
    assert main(["convert", str(tmp_path / "sim"), str(tmp_path / "out"), "--window", "15", "--workers", "1",
                 "--tail", "pad", "--frame", "car"]) == 0
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["parameters"]["window"] == 15 and manifest["parameters"]["tail"] == "pad"
    assert manifest["parameters"]["frame"] == "car"
    assert "points/s" in capsys.readouterr().out


def test_errors_name_the_file_and_exit_nonzero(tmp_path, capsys):
    assert main(["convert", str(tmp_path / "missing"), str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "sequences.json" in err and "no such file" in err
