"""A simulator that writes a complete dataset in the RadarScenes layout, with ground truth.

Layout written under ``OUT``::

    OUT/data/sequences.json            {"n_sequences", "sequences": {name: {"category", ...}}}
    OUT/data/sensors.json              radar_1..4 default mountings
    OUT/data/<sequence>/radar_data.h5  radar_data + odometry (official field order)
    OUT/data/<sequence>/scenes.json    one scene per scan, chained by next_timestamp
    OUT/data/<sequence>/camera/        empty (image_name is written, images are not)
    OUT/ground_truth/<sequence>.parquet  every simulated object's 100 Hz state + manoeuvre
    OUT/ground_truth/simulation.json     preset, seed, radar noise, manoeuvre codes

Sequence categories: ``train``, ``validation`` and ``test`` (ordinary traffic,
``sequence_<n>``; ``test`` is the held-out split nothing trains or selects on, drawn like
validation's with its own seeds) and the two out-of-distribution test drives,
``sequence_eight`` with category ``eight`` and ``sequence_follow`` with category
``follow``. Every sequence is a separate recording (own seed, own scenario, own time
base), never mixed into another split: the official helper's ``get_training_sequences``
(category == "train") ignores all but train. The test sequences come last in the plan
(after the drives), so every earlier sequence keeps the seed ``(seed, index)`` and time base
it had before the test split existed.

Everything is written to ``OUT.partial-<pid>`` and renamed to ``OUT`` at the end.

Example:
    >>> import tempfile, pathlib
    >>> out = simulate_dataset(pathlib.Path(tempfile.mkdtemp()) / "sim", preset="smoke", seed=1)
    >>> sorted(p.name for p in (out / "data").iterdir())[:2]
    ['sensors.json', 'sequence_1']
"""

from __future__ import annotations

import binascii
import hashlib
import json
import math
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datamodules import files, layout, trajectories
from datamodules.layout import Label, Manoeuvre
from datamodules.radar_model import EgoAtScan, ObjectsAtScan, RadarModel, clutter_detections, object_detections, scan_schedule

TIMESTAMP_BASE_US = 1_600_000_000_000_000
ODOMETRY_PERIOD_US = 1_000_000 // trajectories.SAMPLE_RATE_HZ
CAMERA_PERIOD_US = 66_667
TRACK_GAP_US = 500_000  # RadarScenes: a new track_id after > 500 ms unseen
GROUND_TRUTH_MARGIN_US = 200_000


@dataclass(frozen=True)
class Preset:
    """Sizes of a simulated corpus."""

    name: str
    n_train: int
    n_validation: int
    duration_s: float
    vehicles_per_minute: float
    vulnerable_per_minute: float
    clutter_per_scan: float
    eight_duration_s: float
    follow_duration_s: float
    n_test: int  # held-out traffic sequences, drawn like validation's


PRESETS = {
    "smoke": Preset("smoke", 2, 1, 14.0, 40.0, 8.0, 15.0, 16.0, 16.0, n_test=1),
    "default": Preset("default", 8, 3, 60.0, 24.0, 6.0, 40.0, 60.0, 60.0, n_test=3),
    # Sized to the paper: ~5000 training and ~2000 validation windows of K = 100 (and as
    # many held-out test windows as validation's).
    "paper": Preset("paper", 45, 19, 150.0, 24.0, 4.0, 60.0, 180.0, 180.0, n_test=19),
}

_VEHICLE_MIX = ((Label.CAR, 0.78, (4.5, 1.8)), (Label.LARGE_VEHICLE, 0.1, (5.8, 2.1)),
                (Label.TRUCK, 0.08, (10.0, 2.5)), (Label.BUS, 0.04, (12.0, 2.55)))
_VULNERABLE_MIX = ((Label.PEDESTRIAN, 0.5, (0.5, 0.5), 1.4), (Label.BICYCLE, 0.35, (1.8, 0.6), 5.0),
                   (Label.MOTORIZED_TWO_WHEELER, 0.15, (2.1, 0.8), 8.0))
_RCS_MEAN = {Label.CAR: 5.0, Label.LARGE_VEHICLE: 8.0, Label.TRUCK: 12.0, Label.BUS: 12.0,
             Label.PEDESTRIAN: -8.0, Label.BICYCLE: -3.0, Label.MOTORIZED_TWO_WHEELER: 0.0}

RADAR_DTYPE = np.dtype([
    ("timestamp", "<u8"), ("sensor_id", "u1"), ("range_sc", "<f4"), ("azimuth_sc", "<f4"), ("rcs", "<f4"),
    ("vr", "<f4"), ("vr_compensated", "<f4"), ("x_cc", "<f4"), ("y_cc", "<f4"), ("x_seq", "<f4"),
    ("y_seq", "<f4"), ("uuid", "S32"), ("track_id", "S32"), ("label_id", "u1"),
])
ODOMETRY_DTYPE = np.dtype([("timestamp", "<u8"), ("x_seq", "<f4"), ("y_seq", "<f4"), ("yaw_seq", "<f4"),
                           ("vx", "<f4"), ("yaw_rate", "<f4")])


@dataclass
class SimObject:
    """One simulated road user: its 100 Hz track from grid sample ``start``."""

    object_id: int
    label: Label
    length: float
    width: float
    start: int
    track: dict


def _ego_track(kind: str, rng, n_samples: int, target: dict | None = None):
    duration = (n_samples - 1) / trajectories.SAMPLE_RATE_HZ
    if kind == "eight":
        zeros = np.zeros(n_samples)
        return {"x": zeros, "y": zeros, "yaw": zeros, "speed": zeros, "yaw_rate": zeros}
    if kind == "follow":
        return _follower(target, n_samples)
    program = trajectories.random_vehicle_program(rng, duration + 1.0, float(rng.uniform(5.0, 12.0)), max_speed=15.0,
                                                  turn_radius=(20.0, 80.0))
    track = trajectories.integrate(program, 0.0, 0.0, float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(5.0, 12.0)))
    return {k: v[:n_samples] for k, v in track.items()}


def _follower(target: dict, n_samples: int, lag_s: float = 1.5, standstill_gap: float = 8.0):
    """The ego drives the target's path, ``lag_s`` behind it in time and a gap behind in space.

    ``target`` starts ``lead`` samples before the recording (see ``_follow_scene``), so the
    ego's arc length ``s_target(t - lag) - gap`` is defined from the first sample.
    """
    lead = target["lead"]
    step = np.hypot(np.diff(target["x"]), np.diff(target["y"]))
    arc = np.r_[0.0, np.cumsum(step)]
    lag = int(round(lag_s * trajectories.SAMPLE_RATE_HZ))
    idx = np.arange(n_samples) + lead - lag
    s_ego = arc[idx] - standstill_gap
    x = np.interp(s_ego, arc, target["x"])
    y = np.interp(s_ego, arc, target["y"])
    yaw = np.interp(s_ego, arc, target["yaw"])
    speed = np.gradient(s_ego, trajectories.DT)
    yaw_rate = np.gradient(yaw, trajectories.DT)
    return {"x": x, "y": y, "yaw": yaw, "speed": np.maximum(speed, 0.0), "yaw_rate": yaw_rate}


def _spawn_objects(rng, preset: Preset, ego: dict, n_samples: int) -> list[SimObject]:
    """Traffic around the ego: same-direction, oncoming and crossing vehicles; a few VRUs."""
    duration = (n_samples - 1) / trajectories.SAMPLE_RATE_HZ
    objects = []
    n_vehicles = rng.poisson(preset.vehicles_per_minute * duration / 60.0)
    n_vulnerable = rng.poisson(preset.vulnerable_per_minute * duration / 60.0)
    for i in range(n_vehicles + n_vulnerable):
        vehicle = i < n_vehicles
        start = int(rng.integers(0, max(n_samples - 4 * trajectories.SAMPLE_RATE_HZ, 1)))
        life = float(rng.uniform(8.0, 30.0))
        life = min(life, (n_samples - 1 - start) / trajectories.SAMPLE_RATE_HZ)
        ex, ey, eyaw, espeed = ego["x"][start], ego["y"][start], ego["yaw"][start], ego["speed"][start]
        if vehicle:
            choice = rng.choice(len(_VEHICLE_MIX), p=[m[1] for m in _VEHICLE_MIX])
            label, _, (length, width) = _VEHICLE_MIX[choice]
            length *= float(rng.uniform(0.9, 1.1))
            width *= float(rng.uniform(0.95, 1.05))
            flow = rng.choice(["same", "oncoming", "crossing"], p=[0.6, 0.2, 0.2])
            if flow == "same":
                lon = float(rng.uniform(-15.0, 70.0))
                lat = float(rng.choice([-7.0, -3.5, 3.5, 7.0] if abs(lon) < 12 else [-7.0, -3.5, 0.0, 3.5, 7.0]))
                rel_yaw = float(rng.normal(0.0, 0.05))
                speed = float(np.clip(espeed + rng.normal(0.0, 2.5), 2.0, 20.0))
            elif flow == "oncoming":
                lon, lat = float(rng.uniform(30.0, 90.0)), float(rng.choice([3.5, 7.0]))
                rel_yaw = np.pi + float(rng.normal(0.0, 0.05))
                speed = float(rng.uniform(6.0, 16.0))
            else:
                lon, lat = float(rng.uniform(15.0, 50.0)), float(rng.uniform(-30.0, 30.0))
                rel_yaw = float(np.sign(-lat) or 1.0) * np.pi / 2 + float(rng.normal(0.0, 0.1))
                speed = float(rng.uniform(3.0, 12.0))
            program = trajectories.random_vehicle_program(rng, life + 0.5, speed, max_speed=22.0)
        else:
            choice = rng.choice(len(_VULNERABLE_MIX), p=[m[1] for m in _VULNERABLE_MIX])
            label, _, (length, width), typical = _VULNERABLE_MIX[choice]
            lon, lat = float(rng.uniform(5.0, 50.0)), float(rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 10.0))
            rel_yaw = float(rng.uniform(-np.pi, np.pi))
            speed = float(typical * rng.uniform(0.7, 1.3))
            program = trajectories.walk_program(rng, life + 0.5)
        c, s = np.cos(eyaw), np.sin(eyaw)
        track = trajectories.integrate(program, ex + c * lon - s * lat, ey + s * lon + c * lat, eyaw + rel_yaw, speed)
        n = int(round(life * trajectories.SAMPLE_RATE_HZ)) + 1
        track = {k: v[:n] for k, v in track.items()}
        objects.append(SimObject(i, label, float(length), float(width), start, track))
    return objects


def _scene_objects(kind: str, rng, preset: Preset, n_samples: int):
    """Ego track and objects of one sequence of the given kind (traffic, eight, follow)."""
    duration = (n_samples - 1) / trajectories.SAMPLE_RATE_HZ
    if kind == "traffic":
        ego = _ego_track(kind, rng, n_samples)
        return ego, _spawn_objects(rng, preset, ego, n_samples)
    if kind == "eight":
        ego = _ego_track(kind, rng, n_samples)
        track = trajectories.figure_eight_track(duration, 30.0, 0.0, 18.0, 8.0)
        return ego, [SimObject(0, Label.CAR, 4.6, 1.85, 0, track)]
    # follow: the target starts `lead` samples early so the follower has a path behind it.
    lead = 10 * trajectories.SAMPLE_RATE_HZ
    program = trajectories.follow_road_program(rng, duration + lead / trajectories.SAMPLE_RATE_HZ + 1.0, 12.0)
    full = trajectories.integrate(program, 0.0, 0.0, 0.0, 12.0)
    full["lead"] = lead
    ego = _ego_track(kind, rng, n_samples, target=full)
    track = {k: v[lead : lead + n_samples] for k, v in full.items() if k != "lead"}
    return ego, [SimObject(0, Label.CAR, 4.7, 1.85, 0, track)]


def _interp(track: dict, position: np.ndarray, key: str) -> np.ndarray:
    i = np.clip(np.floor(position).astype(np.int64), 0, len(track[key]) - 2)
    w = position - i
    return (1.0 - w) * track[key][i] + w * track[key][i + 1]


def simulate_sequence(name: str, kind: str, seed_sequence, preset: Preset, duration_s: float, t_base: int,
                      model: RadarModel = RadarModel()):
    """Simulate one sequence.

    Returns:
        ``(radar, odometry, scenes, ground_truth)``: structured arrays in the file dtypes,
        the scenes.json content and a pyarrow Table of ground truth.
    """
    rng = np.random.default_rng(seed_sequence)
    n_samples = int(round(duration_s * trajectories.SAMPLE_RATE_HZ)) + 1
    ego, objects = _scene_objects(kind, rng, preset, n_samples)
    odo_ts = t_base + np.arange(n_samples, dtype=np.int64) * ODOMETRY_PERIOD_US
    scan_ts, scan_sensor = scan_schedule(rng, t_base, int(odo_ts[-1]) - ODOMETRY_PERIOD_US, model)
    odo_index = np.clip(np.round((scan_ts - t_base) / ODOMETRY_PERIOD_US).astype(np.int64), 0, n_samples - 1)
    # The ego is taken at its nearest odometry sample during a scan (<= 5 ms off in time),
    # so positions in the file follow from the odometry exactly as in the real data.
    ego_scan = EgoAtScan(*(ego[k][odo_index] for k in ("x", "y", "yaw", "speed", "yaw_rate")))

    pair_scan, pair_object, states = [], [], []
    for obj in objects:
        position = (scan_ts - t_base) / ODOMETRY_PERIOD_US - obj.start
        inside = np.flatnonzero((position >= 0) & (position <= len(obj.track["x"]) - 1))
        if inside.size == 0:
            continue
        pair_scan.append(inside)
        pair_object.append(np.full(inside.size, obj.object_id))
        states.append(np.stack([_interp(obj.track, position[inside], k)
                                for k in ("x", "y", "yaw", "vx", "vy", "speed", "yaw_rate")]))
    if pair_scan:
        pair_scan, pair_object = np.concatenate(pair_scan), np.concatenate(pair_object)
        states = np.concatenate(states, axis=1)
    else:
        pair_scan, pair_object, states = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((7, 0))
    by_id = {obj.object_id: obj for obj in objects}
    dims = np.array([[by_id[i].length, by_id[i].width, by_id[i].label] for i in pair_object]).reshape(-1, 3)
    pairs = ObjectsAtScan(*states, length=dims[:, 0], width=dims[:, 1], label=dims[:, 2].astype(np.int64))
    pair_of_point, obj_cols = object_detections(rng, scan_sensor[pair_scan], ego_scan.take(pair_scan), pairs, model)
    obj_scan = pair_scan[pair_of_point]
    obj_id = pair_object[pair_of_point]
    clutter_scan, clutter_cols = clutter_detections(rng, scan_sensor, ego_scan, preset.clutter_per_scan, model)

    # Track ids: one per continuous segment of an object's detections (gap > 500 ms splits).
    track_ids = np.zeros(len(obj_scan), dtype="S32")
    gt_tables = []
    for oid in np.unique(obj_id):
        mine = np.flatnonzero(obj_id == oid)
        scan_times = np.unique(scan_ts[obj_scan[mine]])
        segment_of_time = np.r_[0, np.cumsum(np.diff(scan_times) > TRACK_GAP_US)]
        segment = segment_of_time[np.searchsorted(scan_times, scan_ts[obj_scan[mine]])]
        for seg in np.unique(segment):
            tid = hashlib.md5(f"{name}/{oid}/{seg}".encode()).hexdigest().encode()
            track_ids[mine[segment == seg]] = tid
            times = scan_times[segment_of_time == seg]
            gt_tables.append(_ground_truth_rows(name, by_id[int(oid)], tid.decode(), int(times[0]), int(times[-1]), t_base))

    labels = np.array([by_id[i].label for i in obj_id], dtype=np.uint8)
    rcs_mean = np.array([_RCS_MEAN[Label(int(l))] for l in labels]) if len(labels) else np.zeros(0)
    n_obj, n_clutter = len(obj_scan), len(clutter_scan)
    scan_of_row = np.concatenate([obj_scan, clutter_scan])
    order = np.argsort(scan_of_row, kind="stable")
    radar = np.empty(n_obj + n_clutter, dtype=RADAR_DTYPE)
    radar["timestamp"] = scan_ts[scan_of_row[order]].astype(np.uint64)
    radar["sensor_id"] = scan_sensor[scan_of_row[order]]
    for key in ("range_sc", "azimuth_sc", "vr", "vr_compensated", "x_cc", "y_cc", "x_seq", "y_seq"):
        radar[key] = np.concatenate([obj_cols[key], clutter_cols[key]])[order]
    radar["rcs"] = np.concatenate([rcs_mean + rng.normal(0.0, 4.0, n_obj), rng.normal(-5.0, 6.0, n_clutter)])[order]
    radar["uuid"] = np.frombuffer(binascii.hexlify(rng.bytes(16 * len(radar))), dtype="S32")
    radar["track_id"] = np.concatenate([track_ids, np.zeros(n_clutter, dtype="S32")])[order]
    radar["label_id"] = np.concatenate([labels, np.full(n_clutter, int(Label.STATIC), dtype=np.uint8)])[order]

    odometry = np.empty(n_samples, dtype=ODOMETRY_DTYPE)
    odometry["timestamp"] = odo_ts.astype(np.uint64)
    for key, source in (("x_seq", "x"), ("y_seq", "y"), ("yaw_seq", "yaw"), ("vx", "speed"), ("yaw_rate", "yaw_rate")):
        odometry[key] = ego[source]

    counts = np.bincount(scan_of_row, minlength=len(scan_ts))
    scenes = _scenes_json(name, scan_ts, scan_sensor, counts, odo_index, odo_ts)
    gt = pa.concat_tables(gt_tables) if gt_tables else _ground_truth_rows(name, None, "", 0, -1, t_base)
    return radar, odometry, scenes, gt


GROUND_TRUTH_SCHEMA = pa.schema([
    ("sequence", pa.string()), ("track_id", pa.string()), ("object_id", pa.int32()), ("label_id", pa.int8()),
    ("timestamp", pa.int64()), ("x", pa.float64()), ("y", pa.float64()), ("vx", pa.float64()), ("vy", pa.float64()),
    ("ax", pa.float64()), ("ay", pa.float64()), ("yaw", pa.float64()), ("yaw_rate", pa.float64()),
    ("speed", pa.float64()), ("accel", pa.float64()), ("length", pa.float32()), ("width", pa.float32()),
    ("manoeuvre", pa.int8()),
])


def _ground_truth_rows(name, obj: SimObject | None, track_id: str, first_us: int, last_us: int, t_base: int) -> pa.Table:
    if obj is None:
        return GROUND_TRUTH_SCHEMA.empty_table()
    n = len(obj.track["x"])
    lo = max(int(math.floor((first_us - GROUND_TRUTH_MARGIN_US - t_base) / ODOMETRY_PERIOD_US)) - obj.start, 0)
    hi = min(int(math.ceil((last_us + GROUND_TRUTH_MARGIN_US - t_base) / ODOMETRY_PERIOD_US)) - obj.start + 1, n)
    sl = slice(lo, hi)
    m = hi - lo
    columns = {
        "sequence": pa.array([name] * m, pa.string()), "track_id": pa.array([track_id] * m, pa.string()),
        "object_id": np.full(m, obj.object_id, np.int32), "label_id": np.full(m, int(obj.label), np.int8),
        "timestamp": t_base + (obj.start + np.arange(lo, hi, dtype=np.int64)) * ODOMETRY_PERIOD_US,
    }
    for key in ("x", "y", "vx", "vy", "ax", "ay", "yaw", "yaw_rate", "speed", "accel"):
        columns[key] = obj.track[key][sl]
    columns["length"] = np.full(m, obj.length, np.float32)
    columns["width"] = np.full(m, obj.width, np.float32)
    columns["manoeuvre"] = obj.track["manoeuvre"][sl].astype(np.int8)
    return pa.table(columns, schema=GROUND_TRUTH_SCHEMA)


def _scenes_json(name, scan_ts, scan_sensor, counts, odo_index, odo_ts) -> dict:
    ends = np.cumsum(counts)
    starts = ends - counts
    prev_same, next_same = {}, {}
    last_of_sensor: dict[int, int] = {}
    for t, sensor in zip(scan_ts.tolist(), scan_sensor.tolist()):
        prev_same[t] = last_of_sensor.get(sensor)
        if sensor in last_of_sensor:
            next_same[last_of_sensor[sensor]] = t
        last_of_sensor[sensor] = t
    ts = scan_ts.tolist()
    scenes = {}
    for i, t in enumerate(ts):
        camera_ts = int(ts[0] + round((t - ts[0]) / CAMERA_PERIOD_US) * CAMERA_PERIOD_US)
        scenes[str(t)] = {
            "sensor_id": int(scan_sensor[i]),
            "prev_timestamp": ts[i - 1] if i else None,
            "next_timestamp": ts[i + 1] if i + 1 < len(ts) else None,
            "prev_timestamp_same_sensor": prev_same[t],
            "next_timestamp_same_sensor": next_same.get(t),
            "odometry_timestamp": int(odo_ts[odo_index[i]]),
            "odometry_index": int(odo_index[i]),
            "image_name": f"{camera_ts}.jpg",
            "radar_indices": [int(starts[i]), int(ends[i])],
        }
    return {"sequence_name": name, "first_timestamp": ts[0], "last_timestamp": ts[-1], "scenes": scenes}


def _write_sequence(folder: Path, radar, odometry, scenes: dict, category: str):
    folder.mkdir(parents=True)
    (folder / layout.CAMERA_DIR).mkdir()
    with h5py.File(folder / layout.RADAR_H5, "w") as h5:
        h5.create_dataset("radar_data", data=radar)
        h5.create_dataset("odometry", data=odometry)
    with open(folder / layout.SCENES_JSON, "w") as handle:
        json.dump({**scenes, "category": category}, handle)


def sequence_plan(preset: Preset) -> list[tuple[str, str, str, float]]:
    """``(name, category, kind, duration_s)`` of every sequence of a preset, in order.

    The test sequences come last (numbered after validation's): a sequence's position in
    the plan is its seed's index, so the others keep the seeds they had before.
    """
    plan = []
    for i in range(preset.n_train + preset.n_validation):
        plan.append((f"sequence_{i + 1}", "train" if i < preset.n_train else "validation", "traffic", preset.duration_s))
    plan.append(("sequence_eight", "eight", "eight", preset.eight_duration_s))
    plan.append(("sequence_follow", "follow", "follow", preset.follow_duration_s))
    first = preset.n_train + preset.n_validation
    plan += [(f"sequence_{first + j + 1}", "test", "traffic", preset.duration_s) for j in range(preset.n_test)]
    return plan


def simulate_dataset(out_dir, preset: str = "default", seed: int = 0, model: RadarModel = RadarModel(),
                     progress: bool = False) -> Path:
    """Write a simulated RadarScenes-layout dataset to ``out_dir`` and return it.

    If ``out_dir`` already holds a finished simulation with the same preset (and the
    preset's sizes) and seed it is returned unchanged; any other existing content is an
    error.

    Args:
        out_dir: the dataset root to create.
        preset: ``smoke`` (seconds), ``default`` (well under a minute) or ``paper``.
        seed: the random seed; each sequence draws from ``(seed, index)``.

    Example:
        >>> import tempfile
        >>> root = simulate_dataset(tempfile.mkdtemp() + "/sim", preset="smoke")
        >>> (root / "ground_truth" / "simulation.json").is_file()
        True
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    config = PRESETS[preset]
    out_dir = Path(out_dir)
    files.check_links(out_dir, "dataset folder")  # a link loop would fail only after the whole simulation
    marker = out_dir / layout.GROUND_TRUTH_DIR / layout.SIMULATION_JSON
    if marker.is_file():
        done = json.loads(marker.read_text())
        if done.get("preset") == preset and done.get("seed") == seed and done.get("preset_sizes") == asdict(config):
            return out_dir
        if done.get("preset") == preset and done.get("seed") == seed:
            raise FileExistsError(f"{out_dir}: holds a simulation of preset {preset!r}, seed {seed}, made with other "
                                  f"sizes ({done.get('preset_sizes')}; this version's: {asdict(config)}, e.g. before "
                                  "the test split existed)")
        raise FileExistsError(f"{out_dir}: holds a simulation with preset {done.get('preset')!r}, seed {done.get('seed')}")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir}: exists and is not empty")
    partial = out_dir.with_name(f"{out_dir.name}.partial-{os.getpid()}")
    if partial.exists():
        shutil.rmtree(partial)
    data = partial / layout.DATA_DIR
    truth = partial / layout.GROUND_TRUTH_DIR
    truth.mkdir(parents=True)
    plan = sequence_plan(config)
    entries, counts = {}, {}
    from tqdm.auto import tqdm

    for index, (name, category, kind, duration) in enumerate(tqdm(plan, desc="simulating", unit="sequence", disable=not progress)):
        t_base = TIMESTAMP_BASE_US + index * 10_000_000_000
        radar, odometry, scenes, gt = simulate_sequence(name, kind, [seed, index], config, duration, t_base, model)
        _write_sequence(data / name, radar, odometry, scenes, category)
        pq.write_table(gt, truth / f"{name}.parquet")
        entries[name] = {"category": category, "num_scenes": len(scenes["scenes"]), "duration": duration,
                         "sensors": [f"radar_{k}" for k in sorted(layout.DEFAULT_MOUNTINGS)]}
        counts[name] = int(len(radar))
    with open(data / layout.SEQUENCES_JSON, "w") as handle:
        json.dump({"n_sequences": len(entries), "sequences": entries}, handle, indent=1)
    with open(data / layout.SENSORS_JSON, "w") as handle:
        json.dump({f"radar_{k}": dict(zip(("x", "y", "yaw"), v)) for k, v in layout.DEFAULT_MOUNTINGS.items()}, handle, indent=1)
    meta = {
        "preset": preset, "seed": seed, "preset_sizes": asdict(config), "radar_model": model.to_dict(),
        "noise": model.noise.to_dict(),
        "ground_truth": "object centre (x, y), velocity, acceleration, yaw at 100 Hz in the sequence frame; "
                        "linear interpolation between samples is the simulator's own rule",
        "manoeuvres": {m.name.lower(): int(m) for m in Manoeuvre},
        "labels": {label.name: int(label) for label in Label},
        "splits": {"train": [n for n, c, _, _ in plan if c == "train"],
                   "validation": [n for n, c, _, _ in plan if c == "validation"],
                   "test": [n for n, c, _, _ in plan if c == "test"],
                   "eight": ["sequence_eight"], "follow": ["sequence_follow"]},
        "radar_points": counts,
    }
    with open(truth / layout.SIMULATION_JSON, "w") as handle:
        json.dump(meta, handle, indent=1)
    if out_dir.exists():
        out_dir.rmdir()
    os.replace(partial, out_dir)
    return out_dir
