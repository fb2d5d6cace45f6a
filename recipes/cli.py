"""The ``kalmanbench`` command: one entry point, subcommands dispatched by their first word.

``kalmanbench data simulate|convert ...`` prepares data (datamodules.cli).
"""

from __future__ import annotations

import sys

USAGE = "usage: kalmanbench {data} ...\n  data simulate|convert   make or convert a RadarScenes-layout dataset"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "data":
        from datamodules.cli import main as data_main

        return data_main(rest)
    print(f"kalmanbench: unknown command {command!r}\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
