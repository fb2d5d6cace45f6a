"""The ``kalmanbench`` command: one entry point, subcommands dispatched by their first word.

Example:
    kalmanbench study --preset default --out study
    kalmanbench test --config recipes/configs/imm.yaml
    kalmanbench fit --config recipes/configs/kalmannet.yaml --trainer.max_epochs=5
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

TRAINER_COMMANDS = ("fit", "validate", "test", "predict")
# What a user can cause and fix: bad values, missing or unreadable files, a full or read-only
# disk. Each is one line without a traceback (KALMANBENCH_DEBUG=1 shows it); anything else is
# a bug and keeps its traceback.
USER_ERRORS = (ValueError, OSError, KeyError)
# One line each; `kalmanbench --help` prints these without importing Lightning (it is slow to load).
COMMANDS = {
    "study": "the whole study: data, training, evaluation, report (kalmanbench study --help)",
    "data": "simulate or convert a RadarScenes-layout dataset (kalmanbench data --help)",
    "fit": "train an estimator (LightningCLI: kalmanbench fit --config recipes/configs/kalmannet.yaml)",
    "validate": "validation metrics of an estimator (LightningCLI, like fit)",
    "test": "test metrics on validation, eight and follow (LightningCLI, like fit)",
    "predict": "estimates to Parquet (LightningCLI, like fit)",
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: kalmanbench [--version] [--help] COMMAND ...", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, text in COMMANDS.items()]
    return "\n".join(lines)


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed_version

    try:
        return installed_version("kalmanbench")
    except PackageNotFoundError:
        return "unknown (not installed)"


def trainer_cli(argv: list[str], from_command_line: bool = False):
    """LightningCLI over EstimatorTask and RadarClusterDataModule, data and model linked where
    their values must agree. ``from_command_line``: ``argv`` is the process's own arguments,
    which LightningCLI reads itself (passing them again makes it warn)."""
    from lightning.pytorch.cli import LightningCLI

    from datamodules.clusters import RadarClusterDataModule
    from recipes.task import EstimatorTask

    class KalmanbenchCLI(LightningCLI):
        def add_arguments_to_parser(self, parser) -> None:
            parser.link_arguments("data.precision", "model.precision")
            parser.link_arguments("data.test_splits", "model.test_names")

        def before_instantiate_classes(self) -> None:
            config = self.config[self.subcommand] if self.subcommand else self.config
            share_log_version(config["trainer"].get("logger"))
            if self.subcommand in ("test", "validate") and config.get("verbose") is True:
                # Lightning prints every metric once per dataloader; the task prints one table.
                config["verbose"] = False

    return KalmanbenchCLI(
        EstimatorTask,
        RadarClusterDataModule,
        args=None if from_command_line else argv,
        save_config_kwargs={"overwrite": True},
        parser_kwargs={"prog": "kalmanbench"},
    )


def share_log_version(loggers) -> None:
    """Give every logger of a run that writes to the same ``save_dir/name`` the same version, so
    one run's logs land in one folder (each logger otherwise picks the next free version itself,
    and CSV and TensorBoard end up in version_0 and version_1)."""
    if not isinstance(loggers, list) or len(loggers) < 2:
        return
    groups: dict[tuple[str, str], list] = {}
    for logger in loggers:
        args = getattr(logger, "init_args", None)
        if args is None or args.get("version") is not None or args.get("save_dir") is None:
            continue
        groups.setdefault((str(args.get("save_dir")), str(args.get("name") or "lightning_logs")), []).append(args)
    for (save_dir, name), members in groups.items():
        if len(members) < 2:
            continue
        root = Path(save_dir) / name
        taken = [int(p.name.split("_")[1]) for p in root.glob("version_*") if p.name.split("_")[1].isdigit()] if root.is_dir() else []
        version = max(taken, default=-1) + 1
        for args in members:
            args["version"] = version


def run_reporting_user_errors(command: str, work) -> int:
    """Run ``work``; a user's error (:data:`USER_ERRORS`) becomes one line and exit status 1."""
    try:
        work()
    except USER_ERRORS as err:
        if os.environ.get("KALMANBENCH_DEBUG"):
            raise
        print(f"kalmanbench {command}: error: {err}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    started = time.perf_counter()
    from_command_line = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        print(f"kalmanbench {version()}")
        return 0
    command, rest = argv[0], argv[1:]
    if command == "data":
        from datamodules.cli import main as data_main

        return data_main(rest, started)
    if command == "study":
        from recipes.study import main as study_main

        return study_main(rest)
    if command in TRAINER_COMMANDS:
        if not rest:
            print(f"kalmanbench {command}: a recipe is needed, e.g. kalmanbench {command} --config "
                  f"recipes/configs/kalmannet.yaml; see kalmanbench {command} --help", file=sys.stderr)
            return 2
        return run_reporting_user_errors(command, lambda: trainer_cli(argv, from_command_line))
    print(f"kalmanbench: unknown command {command!r}\n{usage()}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
