"""Every command-line option the project defines says what it is: each argparse parser it builds
(``kalmanbench data``, ``kalmanbench study``, the benchmarks), the top-level ``kalmanbench
--help`` and the task's and data module's options of the trainer commands (LightningCLI's,
from their docstrings) have non-empty help for every option, positional and subcommand.

The parsers are taken without running a command: ``kalmanbench data``'s is built by
``datamodules.cli._parser``; the others are built inside a ``main``, whose ``parse_args`` is
made to hand the parser over instead of parsing."""

from __future__ import annotations

import argparse
import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCHMARKS = sorted((ROOT / "benchmarks").glob("bench_*.py"))


class _Built(Exception):
    def __init__(self, parser):
        super().__init__("parser built")
        self.parser = parser


def _parser_of(main, monkeypatch, *args) -> argparse.ArgumentParser:
    """The parser ``main(*args)`` builds, taken at its ``parse_args`` (nothing runs)."""

    def hand_over(self, *_, **__):
        raise _Built(self)

    with monkeypatch.context() as patch, pytest.raises(_Built) as built:
        patch.setattr(argparse.ArgumentParser, "parse_args", hand_over)
        main(*args)
    return built.value.parser


def undocumented(parser: argparse.ArgumentParser, name: str, prefixes: tuple[str, ...] = ()) -> list[str]:
    """``name option`` for every option, positional or subcommand of ``parser`` (and of its
    subcommands) without help text; options hidden on purpose (``argparse.SUPPRESS``) are
    not listed. ``prefixes``: check only the options whose ``dest`` starts with one of them."""
    parser.format_help()  # a help string that does not format (a stray %) fails here
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            described = {choice.dest: choice.help for choice in action._choices_actions}
            for command, subparser in action.choices.items():
                if not prefixes and not (described.get(command) or "").strip():
                    missing.append(f"{name} {command} (subcommand)")
                missing += undocumented(subparser, f"{name} {command}", prefixes)
            continue
        if action.help == argparse.SUPPRESS or (prefixes and not action.dest.startswith(prefixes)):
            continue
        if not str(action.help or "").strip():
            missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
    return missing


def test_the_checker_finds_an_option_without_help():
    parser = argparse.ArgumentParser(prog="p")
    parser.add_argument("--documented", help="says what it is")
    parser.add_argument("--bare", type=int, default=1)
    commands = parser.add_subparsers(dest="command")
    sub = commands.add_parser("run")  # a subcommand without help
    sub.add_argument("target")
    sub.add_argument("--hidden", help=argparse.SUPPRESS)
    assert undocumented(parser, "p") == ["p --bare", "p run (subcommand)", "p run target"]


def test_every_data_option_has_help():
    from datamodules.cli import _parser

    parser = _parser()
    assert undocumented(parser, "kalmanbench data") == []
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert {"simulate", "convert"} <= set(commands)
    assert {"--workers", "--frame"} <= {o for a in commands["convert"]._actions for o in a.option_strings}


def test_every_study_option_has_help(monkeypatch):
    from recipes.study import main

    parser = _parser_of(main, monkeypatch, [])
    assert parser.prog == "kalmanbench study"
    assert {"--preset", "--seed", "--out"} <= {o for a in parser._actions for o in a.option_strings}
    assert undocumented(parser, "kalmanbench study") == []


def test_every_track_option_has_help():
    from recipes.track import _parser

    parser = _parser()
    assert {"--filter", "--association", "--min-speed", "--figure"} <= {o for a in parser._actions for o in a.option_strings}
    assert undocumented(parser, "kalmanbench track") == []


def test_the_top_level_help_describes_every_command_and_option():
    from recipes.cli import COMMANDS, OPTIONS, usage

    text = usage()
    first = text.splitlines()[0]
    assert set(re.findall(r"\[(--[\w-]+)\]", first)) == set(OPTIONS)
    for name, description in {**COMMANDS, **OPTIONS}.items():
        assert description.strip(), name
        assert re.search(rf"^  {re.escape(name)} +{re.escape(description)}$", text, re.MULTILINE), name


@pytest.mark.parametrize("script", BENCHMARKS, ids=lambda path: path.stem)
def test_every_benchmark_option_has_help(script, monkeypatch):
    monkeypatch.syspath_prepend(str(script.parent))  # the scripts import their siblings
    spec = importlib.util.spec_from_file_location(f"_help_{script.stem}", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    parser = _parser_of(module.main, monkeypatch)
    assert undocumented(parser, script.name) == []


def test_every_option_of_the_task_and_data_module_has_help(monkeypatch):
    """The trainer commands' ``--model.*`` and ``--data.*`` options (help from the docstrings'
    Args); Lightning's own ``--trainer.*`` are Lightning's to document."""
    from lightning.pytorch.cli import LightningCLI

    from recipes.cli import TRAINER_COMMANDS, trainer_cli

    def hand_over(self, parser, args):
        raise _Built(parser)

    monkeypatch.setattr(LightningCLI, "parse_arguments", hand_over)
    with pytest.raises(_Built) as built:
        trainer_cli(["fit", "--help"])
    parser = built.value.parser
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert set(TRAINER_COMMANDS) <= set(commands)
    options = {a.dest for a in commands["fit"]._actions}
    assert {"data.train_split", "data.val_split", "model.learning_rate"} <= options
    assert undocumented(parser, "kalmanbench", prefixes=("model.", "data.")) == []
