"""What a user can cause and fix, reported as one line: shared by the ``kalmanbench`` command
(:mod:`recipes.cli`) and its subcommands (:mod:`recipes.study`), which import it from here so
that neither imports the other for it (both names are also importable from :mod:`recipes.cli`).
"""

from __future__ import annotations

import os
import sys

# What a user can cause and fix: bad values, missing or unreadable files, a full or read-only
# disk. Each is one line without a traceback (KALMANBENCH_DEBUG=1 shows it); anything else is
# a bug and keeps its traceback.
USER_ERRORS = (ValueError, OSError, KeyError)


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
