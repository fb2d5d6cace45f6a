"""The reader: the official layout read unchanged, and every kind of bad input named."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import numpy.lib.recfunctions as rfn
import pytest

from datamodules.radarscenes import RadarScenes, RadarScenesFormatError


@pytest.fixture
def copy_root(smoke_root, tmp_path):
    """A private copy of the smoke dataset to damage."""
    root = tmp_path / "copy"
    shutil.copytree(smoke_root, root)
    return root


def _rewrite(h5_path, dataset, transform):
    with h5py.File(h5_path, "r") as h5:
        data = {name: h5[name][:] for name in h5}
    data[dataset] = transform(data[dataset])
    with h5py.File(h5_path, "w") as h5:
        for name, value in data.items():
            h5.create_dataset(name, data=value)


def test_reads_every_sequence_with_rows_matching_their_scenes(smoke_root):
    dataset = RadarScenes(smoke_root)
    assert set(dataset.sequences.values()) == {"train", "validation", "test", "eight", "follow"}
    assert dataset.sequence_names()[:3] == ["sequence_1", "sequence_2", "sequence_3"]
    # The folder holding sequences.json works as the root too (the official data/ folder).
    assert RadarScenes(smoke_root / "data").sequences == dataset.sequences
    seq = dataset.read_sequence("sequence_1")
    assert seq.rows_total == len(seq.radar["timestamp"]) and seq.nan_rows == 0
    assert seq.radar["timestamp"].dtype == np.int64 and seq.radar["sensor_id"].dtype == np.int8
    assert seq.radar["x_seq"].dtype == np.float64 and seq.radar["track_id"].dtype.kind == "S"
    np.testing.assert_array_equal(seq.radar["timestamp"], seq.scenes.timestamp[seq.row_scene])
    np.testing.assert_array_equal(seq.radar["sensor_id"], seq.scenes.sensor_id[seq.row_scene])
    assert np.all(np.diff(seq.scenes.timestamp) > 0)
    assert seq.scenes.image_name[0].endswith(".jpg")


def test_missing_files_are_named(copy_root):
    (copy_root / "data" / "sequence_2" / "radar_data.h5").unlink()
    dataset = RadarScenes(copy_root)
    with pytest.raises(RadarScenesFormatError, match=r"sequence_2/radar_data\.h5.*no such file"):
        dataset.read_sequence("sequence_2")
    (copy_root / "data" / "sequence_1" / "scenes.json").unlink()
    with pytest.raises(RadarScenesFormatError, match=r"sequence_1/scenes\.json"):
        dataset.read_sequence("sequence_1")
    (copy_root / "data" / "sequences.json").unlink()
    with pytest.raises(RadarScenesFormatError, match=r"sequences\.json"):
        RadarScenes(copy_root)


def test_missing_field_and_wrong_dtype_are_named(copy_root):
    h5_path = copy_root / "data" / "sequence_1" / "radar_data.h5"
    _rewrite(h5_path, "radar_data", lambda a: rfn.drop_fields(a, "vr_compensated", usemask=False))
    with pytest.raises(RadarScenesFormatError, match=r"radar_data\.h5: field 'radar_data/vr_compensated'.*missing"):
        RadarScenes(copy_root).read_sequence("sequence_1")
    h5_path = copy_root / "data" / "sequence_2" / "radar_data.h5"

    def float_timestamps(a):
        dtype = [(n, "<f8" if n == "timestamp" else a.dtype[n]) for n in a.dtype.names]
        return a.astype(dtype)

    _rewrite(h5_path, "odometry", float_timestamps)
    with pytest.raises(RadarScenesFormatError, match=r"field 'odometry/timestamp': expected an integer dtype; found dtype float64"):
        RadarScenes(copy_root).read_sequence("sequence_2")


def test_non_monotonic_timestamps_and_broken_chains_are_named(copy_root):
    h5_path = copy_root / "data" / "sequence_1" / "radar_data.h5"

    def swap(a):
        a = a.copy()
        a["timestamp"][[3, 4]] = a["timestamp"][[4, 3]]
        return a

    _rewrite(h5_path, "odometry", swap)
    with pytest.raises(RadarScenesFormatError, match=r"'odometry/timestamp': expected strictly increasing"):
        RadarScenes(copy_root).read_sequence("sequence_1")
    scenes_path = copy_root / "data" / "sequence_2" / "scenes.json"
    content = json.loads(scenes_path.read_text())
    keys = list(content["scenes"])
    content["scenes"][keys[5]]["next_timestamp"] = None  # the chain stops early
    scenes_path.write_text(json.dumps(content))
    with pytest.raises(RadarScenesFormatError, match=r"scenes\.json: field 'scenes': expected all .* reachable"):
        RadarScenes(copy_root).read_sequence("sequence_2")
    del content["scenes"][keys[7]]["radar_indices"]
    content["scenes"][keys[5]]["next_timestamp"] = int(keys[6])
    scenes_path.write_text(json.dumps(content))
    with pytest.raises(RadarScenesFormatError, match=rf"field 'scenes\.{keys[7]}\.radar_indices'"):
        RadarScenes(copy_root).read_sequence("sequence_2")


def test_truncated_and_corrupted_files_are_named(copy_root):
    h5_path = copy_root / "data" / "sequence_1" / "radar_data.h5"
    raw = h5_path.read_bytes()
    h5_path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(RadarScenesFormatError, match=r"sequence_1/radar_data\.h5"):
        RadarScenes(copy_root).read_sequence("sequence_1")
    scenes_path = copy_root / "data" / "sequence_2" / "scenes.json"
    scenes_path.write_text(scenes_path.read_text()[:1000])
    with pytest.raises(RadarScenesFormatError, match=r"sequence_2/scenes\.json: field '<file>': expected valid JSON"):
        RadarScenes(copy_root).read_sequence("sequence_2")


def test_nan_rows_are_skipped_and_counted(copy_root):
    h5_path = copy_root / "data" / "sequence_1" / "radar_data.h5"
    with h5py.File(h5_path, "r") as h5:
        n = len(h5["radar_data"])

    def nan_tail(a):  # like real sequences 149-157: the last rows lose their positions
        a = a.copy()
        a["x_seq"][-7:] = np.nan
        a["y_seq"][-7:] = np.nan
        a["vr_compensated"][-9:] = np.nan
        return a

    _rewrite(h5_path, "radar_data", nan_tail)
    seq = RadarScenes(copy_root).read_sequence("sequence_1")
    assert seq.nan_rows == 9 and seq.rows_total == n
    assert len(seq.radar["x_seq"]) == n - 9 and np.isfinite(seq.radar["x_seq"]).all()
    assert len(seq.row_scene) == n - 9


def test_real_layout_variants_are_accepted(copy_root):
    """Unsigned/signed widths, variable-length ids and a missing sensors.json all read."""
    h5_path = copy_root / "data" / "sequence_1" / "radar_data.h5"
    original = RadarScenes(copy_root).read_sequence("sequence_1")

    def variant(a):
        vlen = h5py.string_dtype("utf-8")
        dtype = [(n, "<i4" if n == "label_id" else vlen if n == "track_id" else a.dtype[n]) for n in a.dtype.names]
        out = np.empty(len(a), dtype=dtype)
        for n in a.dtype.names:
            out[n] = a[n].astype(str).astype(object) if n == "track_id" else a[n]
        return out

    _rewrite(h5_path, "radar_data", variant)
    (copy_root / "data" / "sensors.json").unlink()
    dataset = RadarScenes(copy_root)
    assert dataset.mounting_source == "default"
    seq = dataset.read_sequence("sequence_1")
    np.testing.assert_array_equal(seq.radar["track_id"], original.radar["track_id"])
    np.testing.assert_array_equal(seq.radar["label_id"], original.radar["label_id"])


def test_design_layout_with_sequences_under_data_is_read_too(smoke_root, tmp_path):
    """sequences.json at the root and sequences in data/<sequence>/ (docs/design.md's wording)."""
    root = tmp_path / "flat"
    shutil.copytree(smoke_root / "data", root / "data")
    shutil.move(root / "data" / "sequences.json", root / "sequences.json")
    shutil.move(root / "data" / "sensors.json", root / "sensor.json")
    dataset = RadarScenes(root)
    assert dataset.mounting_source.endswith("sensor.json")
    seq = dataset.read_sequence("sequence_1")
    assert seq.path == root / "data" / "sequence_1" and seq.rows_total > 0
