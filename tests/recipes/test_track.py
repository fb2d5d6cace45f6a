"""``kalmanbench track`` on the smoke simulation: the followed car is tracked under one or a
few ids, the tracks land in Parquet, and bad input is named."""

from __future__ import annotations

import json
import re
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from recipes.track import TRACK_COLUMNS, main


def test_the_followed_car_is_tracked_with_few_ids(smoke_root, tmp_path, capsys):
    out = tmp_path / "tracked"
    assert main([str(smoke_root), str(out), "--sequences", "sequence_follow", "--figure", "--no-progress"]) == 0
    assert "sequence_follow:" in capsys.readouterr().out
    table = pq.read_table(out / "tracks" / "sequence_follow.parquet")
    assert table.column_names == list(TRACK_COLUMNS)
    rows = {k: table.column(k).to_numpy(zero_copy_only=False) for k in ("scan", "track_id", "confirmed", "timestamp")}
    pairs = rows["scan"].astype(np.int64) * 1_000_000 + rows["track_id"]
    assert len(np.unique(pairs)) == len(pairs)  # a track once per scan
    assert (np.diff(rows["timestamp"]) >= 0).all()
    summary = json.loads((out / "summary.json").read_text())
    entry = summary["sequences"]["sequence_follow"]
    assert entry["category"] == "follow" and summary["settings"]["filter"] == "imm"
    assert 1 <= entry["confirmed_tracks"] <= 3  # measured: 3 (the car ahead, and two short-lived)
    no_tracks = entry["gospa_cutoff_m"] * math.sqrt(entry["objects_per_scan_mean"] / 2)  # every object missed
    assert entry["gospa_mean"] < 0.8 * no_tracks, (entry["gospa_mean"], no_tracks)  # measured: 2.38 against 3.53
    assert (out / "tracks.png").stat().st_size > 10_000
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]


@pytest.mark.parametrize("arguments, message", [
    (["--sequences", "sequence_99"], r"no sequences \['sequence_99'\]"),
    (["--categories", "highway"], r"--categories: \['highway'\] are not categories"),
    (["--cluster-distance", "-1"], "--cluster-distance: expected a positive number"),
    (["--max-misses", "0"], "--max-misses: expected an integer >= 1"),
], ids=["unknown-sequence", "unknown-category", "negative-distance", "no-misses"])
def test_bad_input_is_named(smoke_root, tmp_path, capsys, arguments, message):
    assert main([str(smoke_root), str(tmp_path / "out"), "--no-progress", *arguments]) == 1
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_a_missing_dataset_is_named(tmp_path, capsys):
    assert main([str(tmp_path / "nowhere"), str(tmp_path / "out"), "--no-progress"]) == 1
    assert "nowhere" in capsys.readouterr().err
