"""The ``kalmanbench`` command: one entry point, subcommands dispatched by their first word.

    kalmanbench study [--preset P] [--data ROOT] [--out DIR]   the whole study: data, training, report
    kalmanbench data simulate|convert ...        make or convert a RadarScenes-layout dataset
    kalmanbench fit|validate|test|predict ...    LightningCLI over EstimatorTask + RadarClusterDataModule

Example:
    kalmanbench test --config recipes/configs/imm.yaml
    kalmanbench fit --config recipes/configs/kalmannet.yaml --trainer.max_epochs=5
"""

from __future__ import annotations

import sys

from lightning.pytorch.cli import LightningCLI

TRAINER_COMMANDS = ("fit", "validate", "test", "predict")
USAGE = __doc__.split("\n\n")[1]


class KalmanbenchCLI(LightningCLI):
    """LightningCLI whose data and model share the values that must agree."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.link_arguments("data.precision", "model.precision")
        parser.link_arguments("data.test_splits", "model.test_names")


def trainer_cli(argv: list[str]) -> KalmanbenchCLI:
    from datamodules.clusters import RadarClusterDataModule
    from recipes.task import EstimatorTask

    return KalmanbenchCLI(
        EstimatorTask,
        RadarClusterDataModule,
        args=argv,
        save_config_kwargs={"overwrite": True},
        parser_kwargs={"prog": "kalmanbench"},
    )


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "data":
        from datamodules.cli import main as data_main

        return data_main(rest)
    if command == "study":
        from recipes.study import main as study_main

        return study_main(rest)
    if command in TRAINER_COMMANDS:
        try:
            trainer_cli(argv)
        except (RuntimeError, ValueError, FileNotFoundError, TypeError) as err:
            # Recipe mistakes (nothing to learn, no dataset, schema mismatch) are the user's to
            # fix: say what, without a traceback.
            print(f"kalmanbench {command}: error: {err}", file=sys.stderr)
            return 1
        return 0
    print(f"kalmanbench: unknown command {command!r}\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
