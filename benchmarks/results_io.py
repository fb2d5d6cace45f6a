"""The benchmarks' JSON results, written whole or not at all (a temporary name, then a rename)."""

from __future__ import annotations

import json
from pathlib import Path


def write_json(path, payload) -> None:
    """Write ``payload`` as indented JSON to ``path`` (its folder made if need be)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(path)
    print(f"wrote {path}")
