"""Shared fixtures: one smoke simulation and its conversion per test session (data, recipes)."""

from __future__ import annotations

import os

import pytest

# Every kernel output and scratch the tests' kernels see starts as NaN bytes: a kernel that
# reads memory it did not write fails the comparison with the torch reference at once,
# whatever ran before it in the process (the CLI tests' subprocesses inherit it).
os.environ.setdefault("KALMANBENCH_POISON", "1")

from datamodules.convert import convert_dataset
from datamodules.simulate import simulate_dataset


@pytest.fixture(scope="session")
def smoke_root(tmp_path_factory):
    return simulate_dataset(tmp_path_factory.mktemp("sim") / "smoke", preset="smoke", seed=0)


@pytest.fixture(scope="session")
def smoke_clusters(smoke_root, tmp_path_factory):
    dst = tmp_path_factory.mktemp("clusters") / "k20"
    manifest = convert_dataset(smoke_root, dst, window=20)
    return dst, manifest
