"""Bad inputs to the conversion and faults around it: each is a clear error or a counted,
reported skip, never a silent change (docs/faults.md lists them with these tests)."""

from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from datamodules import files, layout
from datamodules.conversion_inputs import SUSPECT_REASONS
from datamodules.convert import convert_dataset
from datamodules.sequence_windows import DROP_REASONS
from datamodules.radarscenes import RadarScenes, RadarScenesFormatError
from datamodules.schema import as_arrays, read_split

REPO = Path(__file__).resolve().parents[2]
SEQUENCE = "sequence_1"  # a train sequence of the smoke simulation
FLOATS = ("z", "R", "detection_z", "detection_R", "sensor_pose", "target_state", "target_range", "dt")


@pytest.fixture
def root(smoke_root, tmp_path):
    """A private copy of the smoke dataset to damage."""
    copy = tmp_path / "raw"
    shutil.copytree(smoke_root, copy)
    return copy


def _h5(root, name=SEQUENCE) -> Path:
    return root / "data" / name / "radar_data.h5"


def _edit(path, dataset, change):
    """Rewrite one compound dataset of an h5 file in place: ``change(records)``."""
    with h5py.File(path, "r+") as h5:
        records = h5[dataset][:]
        change(records)
        h5[dataset][...] = records


def _kept_vehicle_row(root, name=SEQUENCE) -> int:
    """A radar row of a vehicle that the clean conversion keeps: the middle one of the
    longest track (its windows cover it)."""
    seq = RadarScenes(root).read_sequence(name)
    track, label = seq.radar["track_id"], seq.radar["label_id"]
    vehicle = np.isin(label, [int(v) for v in layout.ROAD_VEHICLE_LABELS]) & (track != b"")
    names, counts = np.unique(track[vehicle], return_counts=True)
    rows = np.flatnonzero(vehicle & (track == names[np.argmax(counts)]))
    return int(rows[len(rows) // 2])


def _convert(root, dst, **kwargs):
    return convert_dataset(root, dst, window=20, sequences=[SEQUENCE], **kwargs)


def _assert_accounted_and_finite(manifest, dst):
    points = manifest["points"]
    assert set(points["dropped"]) == set(DROP_REASONS)
    assert points["read"] == points["kept"] + sum(points["dropped"].values())
    a = as_arrays(read_split(dst, "train"))
    real = a["step_mask"]
    for column in FLOATS:
        assert np.isfinite(a[column][real]).all(), column
    assert np.abs(a["z"][..., :2]).max() < layout.MAX_COORDINATE_M
    assert np.abs(a["sensor_pose"][..., :2]).max() < layout.MAX_COORDINATE_M
    return a


@pytest.mark.parametrize(("field", "value"), [
    ("range_sc", 1e30), ("range_sc", -1.0), ("vr_compensated", 500.0), ("azimuth_sc", 7.0),
    ("x_seq", 3e38), ("y_cc", -3e38), ("sensor_id", 0),
])
def test_an_implausible_detection_is_dropped_counted_and_named(root, tmp_path, field, value):
    """Case 1 (range 1e30) and case 2 (a coordinate of 3e38): dropped, counted as
    ``implausible``, and a warning names the file, the field and the row."""
    row = _kept_vehicle_row(root)
    _edit(_h5(root), "radar_data", lambda r: r[field].__setitem__(row, value))
    with pytest.warns(UserWarning, match=rf"radar_data\.h5 field 'radar_data/{field}' row {row} = .*expected"):
        manifest = _convert(root, tmp_path / "c")
    assert manifest["points"]["dropped"]["implausible"] == 1
    a = _assert_accounted_and_finite(manifest, tmp_path / "c")
    assert a["detection_z"][..., 0].max() < layout.MAX_RANGE_M and np.abs(a["z"][..., 2:]).max() < layout.MAX_SPEED_M_S


@pytest.mark.parametrize(("field", "value"), [("yaw_seq", np.nan), ("x_seq", np.nan), ("y_seq", np.inf),
                                              ("vx", 1e30), ("yaw_rate", np.nan)])
def test_bad_odometry_drops_its_scans_detections_counted_and_named(root, tmp_path, field, value):
    """Case 1: non-finite or implausible odometry never reaches z, R or sensor_pose: the
    detections of the scans that use that odometry row are dropped, counted as
    ``bad_odometry``, and a warning names the file, the field and the row."""
    dataset = RadarScenes(root)
    seq = dataset.read_sequence(SEQUENCE)
    row = _kept_vehicle_row(root)
    odometry_row = int(seq.scenes.odometry_index[seq.row_scene[row]])
    scans = np.flatnonzero(seq.scenes.odometry_index == odometry_row)
    expected = int(np.isin(seq.row_scene, scans).sum())
    _edit(_h5(root), "odometry", lambda r: r[field].__setitem__(odometry_row, value))
    with pytest.warns(UserWarning, match=rf"{expected} radar detections of {len(scans)} scans dropped for their "
                                         rf"odometry; first: .*radar_data\.h5 field 'odometry/{field}' row {odometry_row}"):
        manifest = _convert(root, tmp_path / "c")
    assert manifest["points"]["dropped"]["bad_odometry"] == expected > 0
    a = _assert_accounted_and_finite(manifest, tmp_path / "c")
    for column in ("ego_x", "ego_y", "ego_yaw", "ego_speed", "ego_yaw_rate"):
        assert np.isfinite(a[column][a["step_mask"]]).all(), column


def test_a_clean_conversion_drops_nothing_as_implausible_and_warns_of_nothing(smoke_clusters):
    _, manifest = smoke_clusters
    assert manifest["points"]["dropped"]["implausible"] == manifest["points"]["dropped"]["bad_odometry"] == 0
    assert manifest["clusters"]["suspect"] == {reason: 0 for reason in SUSPECT_REASONS}
    assert all(not s["notes"] for s in manifest["sequences"])


def test_non_finite_ground_truth_is_named(root, tmp_path):
    path = root / "ground_truth" / f"{SEQUENCE}.parquet"
    table = pq.read_table(path)
    x = table.column("x").to_numpy().copy()
    x[7] = np.nan
    pq.write_table(table.set_column(table.schema.get_field_index("x"), "x", pa.array(x)), path)
    with pytest.raises(RadarScenesFormatError, match=rf"{SEQUENCE}\.parquet: field 'x': expected finite.*found row 7: nan"):
        _convert(root, tmp_path / "c")


def _two_far_apart_tracks(seq):
    """``(scene, track_a, track_b)``: one scan with two vehicle tracks over 40 m apart."""
    track, label = seq.radar["track_id"], seq.radar["label_id"]
    vehicle = np.isin(label, [int(v) for v in layout.ROAD_VEHICLE_LABELS]) & (track != b"")
    x, y = seq.radar["x_seq"], seq.radar["y_seq"]
    for scene in np.unique(seq.row_scene[vehicle]):
        rows = np.flatnonzero(vehicle & (seq.row_scene == scene))
        names = np.unique(track[rows])
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                ra, rb = rows[track[rows] == a], rows[track[rows] == b]
                if np.hypot(x[ra].mean() - x[rb].mean(), y[ra].mean() - y[rb].mean()) > 40:
                    return int(scene), a, b
    raise AssertionError("no scan with two vehicles 40 m apart in the smoke data")


def test_two_vehicles_sharing_a_track_id_are_counted_and_warned_about(root, tmp_path):
    """Case 3: one track_id on two vehicles far apart in one scan (``spread``), and one
    track_id with two label_ids in one scan (``mixed_labels``); counted, warned about, kept."""
    seq = RadarScenes(root).read_sequence(SEQUENCE)
    track, label = seq.radar["track_id"], seq.radar["label_id"]
    scene, a, b = _two_far_apart_tracks(seq)
    rows_a, rows_b = (np.flatnonzero((seq.row_scene == scene) & (track == t)) for t in (a, b))
    # Another scan of track a with two or more detections: one of them gets another vehicle label.
    other_scans = [s for s in np.unique(seq.row_scene[track == a]) if s != scene and ((seq.row_scene == s) & (track == a)).sum() > 1]
    relabelled = int(np.flatnonzero((seq.row_scene == other_scans[0]) & (track == a))[0])
    other = int(layout.Label.TRUCK) if label[relabelled] != int(layout.Label.TRUCK) else int(layout.Label.CAR)
    # The merged cluster mixes labels too where the two vehicles' labels differ.
    mixed = 1 + int(label[rows_a[0]] != label[rows_b[0]])

    def damage(records):
        records["track_id"][rows_b] = a
        records["label_id"][relabelled] = other

    _edit(_h5(root), "radar_data", damage)
    with pytest.warns(UserWarning) as caught:
        manifest = _convert(root, tmp_path / "c")
    messages = [str(w.message) for w in caught]
    assert any(f"{SEQUENCE}: 1 clusters spread wider than {layout.MAX_CLUSTER_SPREAD_M:g} m" in m
               and f"track_id {a.decode()!r} at timestamp {int(seq.scenes.timestamp[scene])}" in m for m in messages), messages
    assert any(f"{SEQUENCE}: {mixed} clusters whose track_id carries detections of more than one label_id" in m
               for m in messages), messages
    assert manifest["clusters"]["suspect"] == {"mixed_labels": mixed, "spread": 1}
    assert manifest["sequences"][0]["clusters"]["suspect"] == manifest["clusters"]["suspect"]
    assert manifest["points"]["read"] == manifest["points"]["kept"] + sum(manifest["points"]["dropped"].values())


def test_an_unknown_category_is_named_with_the_known_ones(root, tmp_path, capsys):
    """Case 4: a typo never becomes a split of its own."""
    import json

    from datamodules.cli import main

    path = root / "data" / "sequences.json"
    content = json.loads(path.read_text())
    content["sequences"]["sequence_2"]["category"] = "tset"
    path.write_text(json.dumps(content))
    assert layout.SEQUENCE_CATEGORIES == ("train", "validation", "test", "eight", "follow")
    with pytest.raises(RadarScenesFormatError, match=r"sequences\.json: field 'sequences\.sequence_2\.category': expected "
                                                     r"one of the known categories \['train', 'validation', 'test', "
                                                     r"'eight', 'follow'\]; found 'tset'"):
        RadarScenes(root)
    dst = tmp_path / "c"
    assert main(["convert", str(root), str(dst), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'tset'" in err and "sequence_2" in err and "Traceback" not in err
    assert not dst.exists()


_SLOW_CONVERTER = textwrap.dedent("""
    import sys, time
    import pyarrow.parquet as pq
    from datamodules import convert

    real = pq.write_table

    def write_then_stall(table, where, **kwargs):  # the temporary is written, not yet renamed
        real(table, where, **kwargs)
        print(where, flush=True)
        time.sleep(120)

    convert.pq.write_table = write_then_stall
    convert.convert_dataset(sys.argv[1], sys.argv[2], window=20, sequences=["sequence_1"])
""")


def test_a_second_conversion_into_the_same_folder_is_refused_and_a_dead_ones_leftovers_are_cleaned(root, tmp_path):
    """Case 5: while one conversion writes into DST another is an error naming DST (it no
    longer sweeps the first one's file in progress); once the first is dead, the next
    conversion deletes its leftover and converts."""
    dst = tmp_path / "c"
    first = subprocess.Popen([sys.executable, "-c", _SLOW_CONVERTER, str(root), str(dst)], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        ready, _, _ = select.select([first.stdout], [], [], 120)
        assert ready, "the first conversion did not reach its write"
        in_progress = Path(first.stdout.readline().strip())
        assert in_progress.name == f".{SEQUENCE}.parquet.tmp-{first.pid}" and in_progress.is_file()
        with pytest.raises(files.FolderBusyError, match=rf"{dst}: another conversion holds it .*pid {first.pid}"):
            _convert(root, dst)
        assert in_progress.is_file()  # the first conversion's file in progress is untouched
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    assert in_progress.is_file() and not files.pid_alive(first.pid)
    manifest = _convert(root, dst)
    assert not in_progress.exists() and not list(dst.glob("**/.*.tmp-*"))
    reference = _convert(root, tmp_path / "reference")
    assert manifest["points"] == reference["points"]
    assert pq.read_table(dst / "train" / f"{SEQUENCE}.parquet").equals(
        pq.read_table(tmp_path / "reference" / "train" / f"{SEQUENCE}.parquet"))


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def test_a_killed_predicts_temporaries_are_removed_by_the_next_run(tmp_path):
    """Case 6: the prediction writer deletes the temporaries of dead processes in its
    folder, and leaves a live writer's, finished files and other files alone."""
    from recipes.predictions import ParquetPredictionWriter

    folder = tmp_path / "predictions"
    folder.mkdir()
    dead = _dead_pid()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = [folder / f".predictions-rank0.parquet.tmp-{dead}", folder / f".predictions-rank1.parquet.tmp-{dead}"]
        keep = [folder / f".predictions-rank0.parquet.tmp-{live.pid}", folder / "predictions-rank0.parquet",
                folder / f".notes.txt.tmp-{dead}", folder / "predictions-rank1.parquet.tmp-x"]
        for path in stale + keep:
            path.write_bytes(b"PAR1 half")
        writer = ParquetPredictionWriter(str(folder))
        # One of two ranks: only its own file's temporaries (the other rank may be writing).
        writer.on_predict_start(types.SimpleNamespace(global_rank=0, world_size=2), None)
        assert not stale[0].exists() and stale[1].exists() and all(p.exists() for p in keep)
        # A single process: every rank's temporaries of dead processes.
        writer.on_predict_start(types.SimpleNamespace(global_rank=0, world_size=1), None)
        assert not any(p.exists() for p in stale) and all(p.exists() for p in keep)
    finally:
        live.kill()
        live.wait()


def test_the_datamodules_arguments_are_checked_by_name(smoke_clusters):
    """Case 7: ``shuffle_buffer=0`` and friends are errors naming the argument (it was
    ``high <= 0`` from deep inside the shuffle)."""
    from datamodules.clusters import ClusterWindows, RadarClusterDataModule

    for argument, value in (("shuffle_buffer", 0), ("batch_size", 0), ("num_workers", -1), ("convert_workers", 0),
                            ("shuffle_buffer", 2.5)):
        with pytest.raises(ValueError, match=rf"^{argument}: {value!r}, expected an integer >= \d"):
            RadarClusterDataModule(str(smoke_clusters[0]), **{argument: value})
    with pytest.raises(ValueError, match=r"test_splits: 'eight', expected a list of split names"):
        RadarClusterDataModule(str(smoke_clusters[0]), test_splits="eight")
    with pytest.raises(ValueError, match=r"^shuffle_buffer: 0, expected an integer >= 1 \(windows held for shuffling\)"):
        ClusterWindows(str(smoke_clusters[0]), "train", window=20, batch_size=4, shuffle=True, shuffle_buffer=0)
    windows = ClusterWindows(str(smoke_clusters[0]), "train", window=20, batch_size=4, shuffle=True, shuffle_buffer=1)
    assert next(iter(windows)).batch_size == torch.Size([4, 20])  # the smallest buffer works


def test_an_output_folder_that_is_a_symlink_loop_is_named(smoke_root, tmp_path, capsys):
    """Case 8: a symbolic link loop (or a dangling link, or a regular file) as the output
    folder is one line naming it, not ``File exists``."""
    from datamodules.cli import main
    from recipes.predictions import ParquetPredictionWriter

    loop = tmp_path / "loop"
    loop.symlink_to(loop.name)
    with pytest.raises(NotADirectoryError, match=rf"{loop}: the conversion's output folder cannot be created: {loop}: "
                                                 r"a symbolic link loop"):
        convert_dataset(smoke_root, loop, window=20, sequences=[SEQUENCE])
    assert main(["convert", str(smoke_root), str(loop / "sub"), "--no-progress", "--sequence", SEQUENCE]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{loop}: a symbolic link loop" in err and "File exists" not in err
    with pytest.raises(NotADirectoryError, match=rf"{loop}: the predictions folder cannot be created: .*symbolic link loop"):
        ParquetPredictionWriter(str(loop)).on_predict_start(types.SimpleNamespace(global_rank=0, world_size=1), None)
    with pytest.raises(NotADirectoryError, match=rf"{loop}: the dataset folder cannot be created: .*symbolic link loop"):
        from datamodules.simulate import simulate_dataset

        simulate_dataset(loop, preset="smoke")
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(NotADirectoryError, match=rf"{dangling}: a symbolic link to .*nowhere.*, which does not exist"):
        files.make_output_dir(dangling)
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(NotADirectoryError, match=rf"{tmp_path / 'file'} exists and is not a folder"):
        files.make_output_dir(tmp_path / "file")
    assert (tmp_path / "file").read_text() == "not a folder" and os.path.islink(loop)


def test_an_integer_measurement_is_refused_naming_the_supported_dtypes():
    """Case 9: int64 z is refused with the supported dtypes and what was found, not with a
    reason about half precision."""
    from estimators.testing import random_sequence
    from estimators.validation import check_step_inputs

    step = random_sequence(batch=2, steps=3)[:, 0]
    step.set(("measurement", "z"), step.get(("measurement", "z")).round().to(torch.int64))
    with pytest.raises(ValueError) as err:
        check_step_inputs(step)
    message = str(err.value)
    assert "('measurement', 'z')" in message and "dtype torch.int64" in message
    assert "torch.float32" in message and "torch.float64" in message and "half precision" not in message
