"""The ``kalmanbench`` command: one entry point, subcommands dispatched by their first word.

Example:
    kalmanbench study --preset default --out study
    kalmanbench test --config recipes/configs/imm.yaml
    kalmanbench fit --config recipes/configs/kalmannet.yaml --trainer.max_epochs=5
    kalmanbench track sim tracked --figure
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

from recipes.errors import run_reporting_user_errors

TRAINER_COMMANDS = ("fit", "validate", "test", "predict")
# One line each; `kalmanbench --help` prints these without importing Lightning (it is slow to load).
COMMANDS = {
    "study": "the whole study: data, training, evaluation, report (kalmanbench study --help)",
    "data": "simulate or convert a RadarScenes-layout dataset (kalmanbench data --help)",
    "fit": "train an estimator (LightningCLI: kalmanbench fit --config recipes/configs/kalmannet.yaml)",
    "validate": "validation metrics of an estimator (LightningCLI, like fit)",
    "test": "test metrics on the held-out test split, eight and follow (LightningCLI, like fit)",
    "predict": "estimates to Parquet (LightningCLI, like fit)",
    "track": "the multi-target tracker over a RadarScenes-layout dataset, tracks to Parquet (kalmanbench track --help)",
}
OPTIONS = {
    "--version": "print the installed version and exit",
    "--help": "print this list and exit (kalmanbench COMMAND --help: that command's options)",
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: kalmanbench [--version] [--help] COMMAND ...", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, text in COMMANDS.items()]
    width = max(map(len, OPTIONS))
    lines += ["", "options:"] + [f"  {name:<{width}}  {text}" for name, text in OPTIONS.items()]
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

        def instantiate_trainer(self, **kwargs):
            """The recipe's trainer, writing checkpoints atomically (unless the recipe names a
            CheckpointIO of its own) and with every checkpoint folder a real path."""
            from lightning.pytorch.plugins.io import CheckpointIO

            from recipes.checkpoints import AtomicCheckpointIO, CheckpointFolders

            config = {**self._get(self.config_init, "trainer", default={}), **kwargs}
            plugins = config.get("plugins")
            plugins = [] if plugins is None else list(plugins) if isinstance(plugins, (list, tuple)) else [plugins]
            if not any(isinstance(plugin, CheckpointIO) for plugin in plugins):
                plugins.append(AtomicCheckpointIO())
            callbacks = config.get("callbacks")
            callbacks = [] if callbacks is None else list(callbacks) if isinstance(callbacks, list) else [callbacks]
            return super().instantiate_trainer(**{**kwargs, "plugins": plugins, "callbacks": [CheckpointFolders(), *callbacks]})

        def _parse_ckpt_path(self) -> None:
            """Lightning's reads a ``--ckpt_path``'s hyper-parameters into the recipe over what the
            recipe says: a new learning rate given on resume is dropped without a word, and a
            linked value (``test_names``, ``precision``) parted from the data module's. Here the
            recipe's values stand: the checkpoint is read (a file that is not one is named), and a
            ``fit`` resumed with other hyper-parameters than the checkpoint's is refused, naming
            each with its old and new value."""
            from recipes.checkpoints import AtomicCheckpointIO
            from recipes.task import RESUME_HYPERPARAMETERS, refuse_changed_hyperparameters

            subcommand = self.config.get("subcommand")
            ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
            if not ckpt_path or not Path(ckpt_path).is_file():  # "last", "best", or missing: Lightning's
                return
            checkpoint = AtomicCheckpointIO().load_checkpoint(ckpt_path, map_location="cpu", weights_only=True)
            if subcommand == "fit":
                model = self.config[subcommand].get("model") or {}
                wanted = {name: model.get(name) for name in RESUME_HYPERPARAMETERS if name in model}
                refuse_changed_hyperparameters(f"checkpoint {str(ckpt_path)!r}", checkpoint.get("hyper_parameters") or {},
                                               wanted)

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


HELP_FLAGS = ("-h", "--help")
# What a trainer command's help text is made of besides the installed packages: the sources of
# the task, the data module and every estimator (the help lists an argument's known subclasses).
HELP_SOURCES = ("recipes", "estimators", "datamodules")
PROJECT_ROOT = Path(__file__).resolve().parents[1]
HELP_ENVIRONMENT = ("JSONARGPARSE_", "LIGHTNING_", "PL_", "KALMANBENCH_", "NO_COLOR", "FORCE_COLOR", "PYTHON_COLORS")


def help_cache_file(command: str) -> Path:
    """Where ``kalmanbench COMMAND --help`` is kept, named by everything its text depends on.

    The help is LightningCLI's, built from Lightning's, the task's, the data module's and the
    estimators' signatures and docstrings: importing Lightning and torch for it takes most of
    ten seconds, which a kept copy saves. The name hashes the Python, the installed packages
    (the site-packages folders' modification times: an install or removal changes them), the
    modification time and size of every source file of the project's packages, the terminal's
    width and the environment variables that could change the text, so any of these changing
    makes a new one (``$KALMANBENCH_CACHE/help``, default ``~/.cache/kalmanbench/help``).
    """
    import hashlib
    import shutil
    import sysconfig

    root = PROJECT_ROOT
    stamp: list = [command, sys.version, sys.executable, shutil.get_terminal_size().columns,
                          bool(getattr(sys.stdout, "isatty", lambda: False)())]
    for folder in sorted({sysconfig.get_paths()[k] for k in ("purelib", "platlib")}):
        stamp.append((folder, os.stat(folder).st_mtime_ns if os.path.isdir(folder) else None))
    for package in HELP_SOURCES:
        for dirpath, dirnames, filenames in os.walk(root / package):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            for name in sorted(f for f in filenames if f.endswith(".py")):
                info = os.stat(os.path.join(dirpath, name))
                stamp.append((os.path.relpath(os.path.join(dirpath, name), root), info.st_mtime_ns, info.st_size))
    stamp += sorted((k, v) for k, v in os.environ.items() if k.startswith(HELP_ENVIRONMENT))
    digest = hashlib.sha256(repr(stamp).encode()).hexdigest()[:20]
    cache = Path(os.environ.get("KALMANBENCH_CACHE", Path.home() / ".cache" / "kalmanbench"))
    return cache / "help" / f"{command}-{digest}.txt"


class _Tee:
    """``sys.stdout`` as it is, with what is written also kept."""

    def __init__(self, stream) -> None:
        self._stream, self.parts = stream, []

    def write(self, text: str) -> int:
        self.parts.append(text)
        return self._stream.write(text)

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def trainer_help(command: str, argv: list[str], from_command_line: bool) -> int:
    """``kalmanbench COMMAND --help``: the kept text if there is one for this installation
    (:func:`help_cache_file`), else LightningCLI's, kept for the next time."""
    try:
        kept = help_cache_file(command)
    except OSError:
        kept = None
    try:
        text = kept.read_text(encoding="utf-8") if kept is not None else None
    except (OSError, UnicodeDecodeError):
        text = None
    if text:
        sys.stdout.write(text)
        sys.stdout.flush()
        return 0
    tee, stdout = _Tee(sys.stdout), sys.stdout
    sys.stdout = tee
    try:
        trainer_cli(argv, from_command_line)
    except SystemExit as done:
        text = "".join(tee.parts)
        if done.code in (0, None) and text and kept is not None:
            _keep(kept, text)
        raise
    finally:
        sys.stdout = stdout
    return 0


def _keep(path: Path, text: str) -> None:
    """Write ``path`` whole or not at all, replacing the command's older kept help; a cache that
    cannot be written is no error."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary.write_text(text, encoding="utf-8")
        os.replace(temporary, path)
        command = path.name.rsplit("-", 1)[0]
        for old in path.parent.glob(f"{command}-*.txt"):
            if old != path:
                old.unlink(missing_ok=True)
    except OSError:
        with contextlib.suppress(OSError):
            temporary.unlink(missing_ok=True)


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
    if command == "track":
        from recipes.track import main as track_main

        return track_main(rest)
    if command in TRAINER_COMMANDS:
        if not rest:
            print(f"kalmanbench {command}: a recipe is needed, e.g. kalmanbench {command} --config "
                  f"recipes/configs/kalmannet.yaml; see kalmanbench {command} --help", file=sys.stderr)
            return 2
        if len(rest) == 1 and rest[0] in HELP_FLAGS:  # kept: LightningCLI's help costs Lightning's import
            return trainer_help(command, argv, from_command_line)
        return run_reporting_user_errors(command, lambda: trainer_cli(argv, from_command_line))
    print(f"kalmanbench: unknown command {command!r}\n{usage()}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
