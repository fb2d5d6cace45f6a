"""The kalmanbench command's process settings: large CPU tensors on 2 MB pages."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

THP = Path("/sys/kernel/mm/transparent_hugepage/enabled")

ALLOCATE = """
import recipes, torch, re
t = torch.ones(64 << 20, dtype=torch.uint8)
print(re.search(r"AnonHugePages:\\s+(\\d+)", open("/proc/self/smaps_rollup").read()).group(1))
"""


def _huge_kb(env: dict) -> int:
    out = subprocess.run([sys.executable, "-c", ALLOCATE], env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not THP.exists() or "[never]" in THP.read_text() or not Path("/proc/self/smaps_rollup").exists(),
                    reason="needs Linux with transparent huge pages")
def test_large_tensors_land_on_huge_pages_unless_the_user_says_otherwise():
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    assert _huge_kb(env) >= 32 << 10  # most of the 64 MB tensor
    assert _huge_kb({**env, "THP_MEM_ALLOC_ENABLE": "0"}) < 8 << 10  # the user's setting wins
