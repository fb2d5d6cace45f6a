"""Fixtures the recipe tests share."""

import pytest


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run the test inside its own temporary folder (relative paths land there)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path
