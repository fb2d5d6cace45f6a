"""The benchmarks' JSON results, written whole or not at all (a temporary name, then a rename), and the
best-of-N timer they share."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path


def write_json(path, payload) -> None:
    """Write ``payload`` as indented JSON to ``path`` (its folder made if need be)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(path)
    print(f"wrote {path}")


def best_of(repeats: int, run) -> float:
    """The least wall time (s) of ``repeats`` calls of ``run``."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best
