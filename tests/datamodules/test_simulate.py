"""The simulator: the RadarScenes layout, ground truth, and the physics it promises."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from datamodules import geometry, trajectories
from datamodules.layout import Label, Manoeuvre, RadarNoise
from datamodules.radar_model import RadarModel
from datamodules.radarscenes import RadarScenes
from datamodules.simulate import PRESETS, sequence_plan, simulate_dataset, simulate_sequence


def _columns(path):
    table = pq.read_table(path)
    return {name: np.asarray(table.column(name).to_pylist() if name in ("track_id", "sequence")
                             else table.column(name).to_numpy()) for name in table.column_names}


def _tracks(path):
    """Ground truth per track_id: ``{track_id: {column: array}}``."""
    gt = _columns(path)
    return {tid: {k: v[gt["track_id"] == tid] for k, v in gt.items()} for tid in np.unique(gt["track_id"])}


def test_layout_and_metadata(smoke_root):
    data = smoke_root / "data"
    sequences = json.loads((data / "sequences.json").read_text())
    assert sequences["n_sequences"] == len(sequences["sequences"]) == 6
    assert sequences["sequences"]["sequence_eight"]["category"] == "eight"
    assert sequences["sequences"]["sequence_follow"]["category"] == "follow"
    assert sequences["sequences"]["sequence_4"]["category"] == "test"
    assert json.loads((data / "sensors.json").read_text())["radar_3"] == {"x": 3.86, "y": 0.70, "yaw": 0.436}
    for name in sequences["sequences"]:
        assert {p.name for p in (data / name).iterdir()} == {"radar_data.h5", "scenes.json", "camera"}
        assert (smoke_root / "ground_truth" / f"{name}.parquet").is_file()
    meta = json.loads((smoke_root / "ground_truth" / "simulation.json").read_text())
    assert meta["noise"] == RadarNoise().to_dict()
    assert meta["manoeuvres"]["brake"] == int(Manoeuvre.BRAKE)
    assert meta["splits"]["eight"] == ["sequence_eight"]
    assert meta["splits"]["test"] == ["sequence_4"] and meta["splits"]["validation"] == ["sequence_3"]
    # Rerunning with the same arguments returns the finished dataset; other ones refuse.
    assert simulate_dataset(smoke_root, "smoke", 0) == smoke_root
    with pytest.raises(FileExistsError):
        simulate_dataset(smoke_root, "smoke", 1)


def test_scenes_chain_sensors_rate_and_dropped_scans(smoke_root):
    seq = RadarScenes(smoke_root).read_sequence("sequence_1")
    content = json.loads((smoke_root / "data" / "sequence_1" / "scenes.json").read_text())["scenes"]
    duration = (seq.scenes.timestamp[-1] - seq.scenes.timestamp[0]) * 1e-6
    for sensor in (1, 2, 3, 4):
        ts = seq.scenes.timestamp[seq.scenes.sensor_id == sensor]
        rate = (len(ts) - 1) / ((ts[-1] - ts[0]) * 1e-6)
        assert 12.5 < rate < 13.6  # 13.5 Hz less ~2% dropped scans
        gaps = np.diff(ts) * 1e-6
        assert gaps.max() > 1.5 / 13.5  # at least one dropped scan somewhere ...
        assert np.median(gaps) == pytest.approx(1 / 13.5, rel=0.01)  # ... with jitter around the period
        chained = [content[str(t)]["next_timestamp_same_sensor"] for t in ts[:-1]]
        assert chained == ts[1:].tolist()
    assert duration > 13.0


def test_ground_truth_is_consistent_and_carries_manoeuvres(smoke_root):
    manoeuvres = set()
    for track in _tracks(smoke_root / "ground_truth" / "sequence_1.parquet").values():
        assert np.all(np.diff(track["timestamp"]) == 10_000)  # 100 Hz
        # Positions are the trapezoidal integral of the velocities (sub-mm per sample).
        np.testing.assert_allclose(np.diff(track["x"]) / 0.01, 0.5 * (track["vx"][1:] + track["vx"][:-1]), atol=1e-6)
        np.testing.assert_allclose(np.diff(track["y"]) / 0.01, 0.5 * (track["vy"][1:] + track["vy"][:-1]), atol=1e-6)
        np.testing.assert_allclose(np.hypot(track["vx"], track["vy"]), track["speed"], atol=1e-9)
        manoeuvres |= set(track["manoeuvre"].tolist())
    assert manoeuvres <= {int(m) for m in Manoeuvre} and len(manoeuvres) >= 4
    eight = _columns(smoke_root / "ground_truth" / "sequence_eight.parquet")
    assert set(eight["manoeuvre"].tolist()) == {int(Manoeuvre.TURN_LEFT), int(Manoeuvre.TURN_RIGHT)}


def test_detections_lie_on_their_object_within_noise(smoke_root):
    """Every road-user detection is near its object's box at the scan time (GT interpolated)."""
    dataset = RadarScenes(smoke_root)
    seq = dataset.read_sequence("sequence_1")
    radar = seq.radar
    moving = radar["track_id"] != b""
    checked = 0
    for track_id, track in _tracks(dataset.ground_truth_path("sequence_1")).items():
        rows = np.flatnonzero(moving & (radar["track_id"] == track_id.encode()))
        t = radar["timestamp"][rows]
        x = np.interp(t, track["timestamp"], track["x"])
        y = np.interp(t, track["timestamp"], track["y"])
        yaw = np.interp(t, track["timestamp"], track["yaw"])
        bx, by = geometry.rotate(radar["x_seq"][rows] - x, radar["y_seq"][rows] - y, -yaw)
        half_l, half_w = track["length"][0] / 2, track["width"][0] / 2
        # Box plus a generous polar noise margin: 3 sigma tangential at 100 m is ~0.8 m.
        margin = 0.5 + 3 * RadarNoise().azimuth_std_edge * radar["range_sc"][rows]
        assert np.all(np.abs(bx) <= half_l + margin) and np.all(np.abs(by) <= half_w + margin)
        checked += len(rows)
    assert checked == moving.sum() > 500


def test_detection_count_falls_with_range():
    """Mean detections of a car per detected scan, as a function of range (RadarScenes-like)."""
    model = RadarModel()
    lam = model.expected_detections(np.array([2.0, 15.0, 35.0, 60.0]), 1.0)
    np.testing.assert_allclose(lam, [12.0, 5.0, 3.5, 1.7], rtol=0.05)
    assert np.all(np.diff(model.expected_detections(np.linspace(2, 100, 50), 1.0)) < 0)


def test_clutter_and_vulnerable_road_users_are_labelled(smoke_root):
    radar = RadarScenes(smoke_root).read_sequence("sequence_2").radar
    static = radar["label_id"] == int(Label.STATIC)
    assert np.all(radar["track_id"][static] == b"")
    # Most clutter is static (compensated Doppler ~ 0); ghosts carry a spurious Doppler.
    assert np.median(np.abs(radar["vr_compensated"][static])) < 0.2
    assert (np.abs(radar["vr_compensated"][static]) > 1.0).mean() > 0.02
    labels = set(radar["label_id"].tolist())
    assert {int(Label.CAR), int(Label.STATIC)} <= labels
    assert labels & {int(Label.PEDESTRIAN), int(Label.BICYCLE), int(Label.MOTORIZED_TWO_WHEELER)}


def test_sequences_are_deterministic_per_seed():
    preset = PRESETS["smoke"]
    a = simulate_sequence("s", "traffic", [5, 0], preset, 6.0, 0)
    b = simulate_sequence("s", "traffic", [5, 0], preset, 6.0, 0)
    c = simulate_sequence("s", "traffic", [6, 0], preset, 6.0, 0)
    assert a[0].tobytes() == b[0].tobytes()
    assert a[0].tobytes() != c[0].tobytes()


def test_the_test_split_is_drawn_like_validation_with_its_own_seeds():
    """Held-out test sequences: ordinary traffic of validation's length, numbered after it,
    last in the plan, so each draws its own seed (seed, index) and every earlier sequence keeps
    the seed (its position) it had before the test split existed."""
    for preset in PRESETS.values():
        plan = sequence_plan(preset)
        categories = [c for _, c, _, _ in plan]
        assert categories.count("test") == preset.n_test == preset.n_validation
        assert categories[: preset.n_train + preset.n_validation + 2] == (
            ["train"] * preset.n_train + ["validation"] * preset.n_validation + ["eight", "follow"])
        tests = [(name, kind, duration) for name, c, kind, duration in plan if c == "test"]
        first = preset.n_train + preset.n_validation
        assert tests == [(f"sequence_{first + j + 1}", "traffic", preset.duration_s) for j in range(preset.n_test)]
        assert len({name for name, _, _, _ in plan}) == len(plan)
    preset = PRESETS["smoke"]
    index = [name for name, _, _, _ in sequence_plan(preset)].index("sequence_4")
    validation = simulate_sequence("v", "traffic", [0, 2], preset, 6.0, 0)
    test = simulate_sequence("v", "traffic", [0, index], preset, 6.0, 0)
    assert validation[0].tobytes() != test[0].tobytes()  # its own world


def test_a_simulation_with_other_preset_sizes_is_not_reused(tmp_path):
    import dataclasses

    out = simulate_dataset(tmp_path / "sim", "smoke", 3)
    marker = out / "ground_truth" / "simulation.json"
    meta = json.loads(marker.read_text())
    meta["preset_sizes"] = dataclasses.asdict(dataclasses.replace(PRESETS["smoke"], n_test=0))  # before the test split
    marker.write_text(json.dumps(meta))
    with pytest.raises(FileExistsError, match="made with other sizes"):
        simulate_dataset(out, "smoke", 3)


def test_figure_eight_is_periodic_and_follow_keeps_a_gap():
    track = trajectories.figure_eight_track(100.0, 30.0, 0.0, 18.0, 8.0)
    period = 2 * np.pi / (8.0 / (18.0 * np.sqrt(2)))
    k = int(round(period * 100))
    assert abs(track["y"][k] - track["y"][0]) < 0.1
    assert np.isclose(track["speed"].max(), 8.0)
    plan = sequence_plan(PRESETS["paper"])
    assert [c for _, c, _, _ in plan].count("train") == PRESETS["paper"].n_train


def test_follow_scene_ego_trails_the_target(smoke_root):
    seq = RadarScenes(smoke_root).read_sequence("sequence_follow")
    gt = _columns(smoke_root / "ground_truth" / "sequence_follow.parquet")
    odo = seq.odometry
    x = np.interp(odo["timestamp"], gt["timestamp"], gt["x"])
    y = np.interp(odo["timestamp"], gt["timestamp"], gt["y"])
    inside = (odo["timestamp"] >= gt["timestamp"].min()) & (odo["timestamp"] <= gt["timestamp"].max())
    cx, cy = geometry.sequence_to_car(x, y, odo["x_seq"], odo["y_seq"], odo["yaw_seq"])
    assert inside.sum() > 500
    assert np.all(cx[inside] > 5.0) and np.all(np.abs(cy[inside]) < 8.0)  # ahead, on the road


def test_the_scattering_law_puts_specular_corner_depth_and_interior_points_where_it_says():
    """A 4 x 2 m box seen from straight behind (every face point on the rear face): the
    specular share gathers at the face point nearest the sensor, face points sit
    ``|N(0, depth_std)|`` inside the face, and the interior share lies deep under the body."""
    from datamodules.radar_model import _face_points

    model, n = RadarModel(), 200_000
    rng = np.random.default_rng(0)
    half_l, half_w = np.full(n, 2.0), np.full(n, 1.0)
    bx, by = _face_points(rng, np.ones(n, np.int64), half_l, half_w, np.full(n, -20.0), np.full(n, 0.0), model)
    assert np.all(np.abs(bx) <= 2.0) and np.all(np.abs(by) <= 1.0)
    deep = bx > -1.0  # more than a metre under the body: only the interior share reaches there
    face = bx < -2.0 + 1.0
    interior_share = deep.mean() / 0.75  # 3/4 of the body lies that deep
    assert abs(interior_share - model.interior_fraction) < 0.005, interior_share
    depth = (bx[face] + 2.0).mean()
    assert abs(depth - model.depth_std * np.sqrt(2 / np.pi)) < 0.02, depth  # half-normal's mean (a few interior points added)
    # Near the sensor's foot (|y| < 0.3 m): the specular share plus the uniform share's 30% of
    # the face (corners sit at |y| = 1): 0.25 + 0.3 * 0.55, not the uniform law's 0.3.
    near = (np.abs(by[face]) < 0.3).mean()
    expected = model.specular_fraction + 0.3 * (1 - model.specular_fraction - model.corner_fraction)
    assert abs(near - expected) < 0.02, (near, expected)
