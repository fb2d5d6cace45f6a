"""Calibration control: a correctly specified filter is consistent on converted point targets.

Why this test exists:
    Comparing estimators' consistency (NEES) on converted radar data only means something
    if the converter's measurement model (each point's ``R``, the Doppler velocity and its
    covariance) is right. This test removes everything else that could make a filter
    inconsistent: the targets are *points* (not the simulator's extended objects, so there
    is no contour offset and no body rotation), their trajectories are drawn from the
    filter's own motion model, and the converter is given the true radar noise. A
    float64 constant-velocity Kalman filter with the true process noise must then have a
    mean NEES of about 4 (the position+velocity block has 4 dof) and about 95% of its
    steps inside the 95% chi-square interval, whether a target gives 1, 3 or 6 detections
    per scan. If it does not, the converter (or the filter) is miscalibrated, and no
    estimator comparison built on the converted data can be trusted.

How the data are made (the writer lives here, not in the simulator):
    * The ego vehicle stands still at the origin of the sequence frame (odometry all
      zeros), so the car and sequence frames coincide and ``vr == vr_compensated``.
    * The four radars scan unsynchronised (:func:`datamodules.radar_model.scan_schedule`,
      with its jitter and dropped scans); one scene is one scan of one sensor.
    * Each target is reported by one sensor only, in every scan of that sensor, so its
      time grid is exactly that sensor's scan times, and the filter's steps are exactly
      the steps the truth was drawn on.
    * Truth: ``x_{k+1} = F(dt_k) x_k + w_k`` with ``w_k ~ N(0, Q(dt_k))`` of
      :class:`~estimators.motion.ConstantVelocity` (per axis ``Gamma = [dt^2/2, dt, 1]``,
      ``Q = q^2 Gamma Gamma^T``): one random acceleration ``a_k ~ N(0, q^2)`` per axis and
      step, which also becomes the acceleration state. A path is drawn first and then
      placed, by a uniform draw of its start, where it stays inside its sensor's field
      of view; the dynamics are translation invariant, so placing it does not change its
      noise.
    * Each detection is the true point plus the simulator's polar noise
      (:func:`datamodules.radar_model.measure`: range, azimuth with its azimuth-dependent
      std, Doppler), all detections of one scan at the same true point, independent
      noise each. Label CAR, one track_id per target.
    * Ground truth is written at the scan times, in the simulator's ground-truth schema,
      so the converter's interpolation returns it exactly.

What it does not cover:
    For a point, the azimuth noise is the only spread of a cluster's line-of-sight angles,
    and the Doppler fit takes the measured angles as exact: a single detection's radial
    velocity errs by ``v_t * azimuth error`` (unmodelled, small at these speeds), and a
    tangential velocity "fitted" from a noise-only aperture would be regression dilution;
    the fit refuses such an aperture (``datamodules.selection.doppler_velocity``,
    ``angle_variance``). Without that refusal the 6-detection case at these speeds
    (up to ``MAX_SPEED``) is over-confident (NEES 4.66, 91.3% inside, measured).
"""

from __future__ import annotations

import binascii
import hashlib
import json
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from datamodules import geometry, layout
from datamodules.clusters import ClusterWindows
from datamodules.convert import convert_dataset
from datamodules.layout import Label, Manoeuvre, RadarNoise
from datamodules.radar_model import EgoAtScan, RadarModel, measure, scan_schedule
from datamodules.simulate import (GROUND_TRUTH_SCHEMA, ODOMETRY_DTYPE, ODOMETRY_PERIOD_US, RADAR_DTYPE,
                                  TIMESTAMP_BASE_US, _scenes_json, _write_sequence)
from estimators import KalmanFilter, keys, rollout
from estimators.metrics import EstimationMetrics
from estimators.motion import ConstantVelocity

SEED = 20240611
SEQUENCE = "sequence_1"
CATEGORY = "validation"
WINDOW = 100
WINDOWS_PER_TRACK = 1
TARGETS_PER_SENSOR = 48  # 192 targets x 100 scans = 19200 filter steps per case
PROCESS_NOISE_STD = 0.5  # q: per-step random acceleration std (m/s^2), truth and filter
MAX_SPEED = 10.0  # initial speed ~ U(0, MAX_SPEED) in a uniform direction (m/s); see the module docstring
# Where a whole path must stay, seen from its sensor: inside the FOV with a margin.
FOV_LIMIT = np.radians(60.0)
RANGE_LIMITS = (5.0, 80.0)
# Bounds of the consistency check (4 dof).
NEES_BOUNDS = (3.6, 4.4)
INSIDE_BOUNDS = (0.93, 0.97)
DETECTION_COUNTS = (1, 3, 6)


def _cv_path(rng, dt: np.ndarray, q: float):
    """A constant-velocity path from the origin with ConstantVelocity's exact discrete noise.

    Returns ``[len(dt) + 1, 6]`` states ``(x, y, vx, vy, ax, ay)``: per step, per axis
    ``(p, v, a) <- (p + dt v + dt^2/2 w, v + dt w, w)`` with ``w ~ N(0, q^2)``, i.e.
    ``F(dt) x + Gamma w`` with ``F_aa = 0`` and ``Q = q^2 Gamma Gamma^T``.
    """
    n = len(dt) + 1
    state = np.zeros((n, 6))
    heading = rng.uniform(-np.pi, np.pi)
    speed = rng.uniform(0.0, MAX_SPEED)
    state[0, 2:4] = speed * np.cos(heading), speed * np.sin(heading)
    state[0, 4:6] = rng.normal(0.0, q, 2)  # the acceleration state: the last step's random acceleration
    w = rng.normal(0.0, q, (n - 1, 2))
    for k in range(n - 1):
        p, v = state[k, 0:2], state[k, 2:4]
        state[k + 1, 0:2] = p + dt[k] * v + 0.5 * dt[k] ** 2 * w[k]
        state[k + 1, 2:4] = v + dt[k] * w[k]
        state[k + 1, 4:6] = w[k]
    return state


def _sensor_polar(x, y, mount):
    """Range and sensor azimuth of car-frame points seen from a mounting ``(x, y, yaw)``."""
    dx, dy = x - mount[0], y - mount[1]
    return np.hypot(dx, dy), geometry.wrap_angle(np.arctan2(dy, dx) - mount[2])


def _placed_path(rng, dt: np.ndarray, mount, q: float):
    """A path (see :func:`_cv_path`) translated to a uniformly drawn start inside the FOV."""
    while True:
        path = _cv_path(rng, dt, q)
        for _ in range(200):
            start_range = rng.uniform(10.0, 40.0)
            start_azimuth = rng.uniform(-np.radians(30.0), np.radians(30.0))
            x0 = mount[0] + start_range * np.cos(mount[2] + start_azimuth)
            y0 = mount[1] + start_range * np.sin(mount[2] + start_azimuth)
            r, az = _sensor_polar(path[:, 0] + x0, path[:, 1] + y0, mount)
            if (r > RANGE_LIMITS[0]).all() and (r < RANGE_LIMITS[1]).all() and (np.abs(az) < FOV_LIMIT).all():
                placed = path.copy()
                placed[:, 0] += x0
                placed[:, 1] += y0
                return placed


def write_point_targets(out, detections: int, seed: int = SEED, targets_per_sensor: int = TARGETS_PER_SENSOR,
                        scans: int = WINDOW * WINDOWS_PER_TRACK, q: float = PROCESS_NOISE_STD,
                        noise: RadarNoise = RadarNoise()):
    """Write one sequence of point targets in the RadarScenes layout plus its ground truth.

    Args:
        out: the dataset root to create (``out/data``, ``out/ground_truth``).
        detections: detections per target and scan (all at the target's true point).
        targets_per_sensor: targets reported by each of the four sensors.
        scans: scans (filter steps) per target: its sensor's first ``scans`` scans.
        q: per-step random acceleration std of the truth (m/s^2).
        noise: the radar noise the detections get.

    Returns:
        ``out``.
    """
    rng = np.random.default_rng(seed)
    model = RadarModel(noise=noise)
    t_base = TIMESTAMP_BASE_US
    duration_us = int((scans + 10) / (model.scan_rate_hz * (1 - model.drop_probability) * 0.98) * 1e6)
    scan_ts, scan_sensor = scan_schedule(rng, t_base, t_base + duration_us, model)
    odo_ts = t_base + np.arange(duration_us // ODOMETRY_PERIOD_US + 2, dtype=np.int64) * ODOMETRY_PERIOD_US
    odo_index = np.clip(np.round((scan_ts - t_base) / ODOMETRY_PERIOD_US).astype(np.int64), 0, len(odo_ts) - 1)

    # Per target: its sensor's first `scans` scans, the truth there, and one row per detection.
    row_scan, row_cols, row_track, gt_tables = [], [], [], []
    for sensor_id in sorted(layout.DEFAULT_MOUNTINGS):
        mount = layout.DEFAULT_MOUNTINGS[sensor_id]
        mine = np.flatnonzero(scan_sensor == sensor_id)
        assert len(mine) >= scans, f"sensor {sensor_id}: only {len(mine)} scans, {scans} wanted"
        mine = mine[:scans]
        dt = np.diff(scan_ts[mine]) * 1e-6
        for j in range(targets_per_sensor):
            object_id = (sensor_id - 1) * targets_per_sensor + j
            track_id = hashlib.md5(f"point/{object_id}".encode()).hexdigest()
            truth = _placed_path(rng, dt, mount, q)
            true_range, true_azimuth = _sensor_polar(truth[:, 0], truth[:, 1], mount)
            los = mount[2] + true_azimuth
            true_vr = truth[:, 2] * np.cos(los) + truth[:, 3] * np.sin(los)  # ego still: over ground
            scan = np.repeat(mine, detections)
            zeros = np.zeros(len(scan))
            ego = EgoAtScan(zeros, zeros, zeros, zeros, zeros)
            cols = measure(rng, np.full(len(scan), sensor_id), ego, np.repeat(true_range, detections),
                           np.repeat(true_azimuth, detections), np.repeat(true_vr, detections), noise)
            row_scan.append(scan)
            row_cols.append(cols)
            row_track.append(np.full(len(scan), track_id.encode(), dtype="S32"))
            m = len(mine)
            gt_tables.append(pa.table({
                "sequence": pa.array([SEQUENCE] * m, pa.string()), "track_id": pa.array([track_id] * m, pa.string()),
                "object_id": np.full(m, object_id, np.int32), "label_id": np.full(m, int(Label.CAR), np.int8),
                "timestamp": scan_ts[mine].astype(np.int64),
                "x": truth[:, 0], "y": truth[:, 1], "vx": truth[:, 2], "vy": truth[:, 3],
                "ax": truth[:, 4], "ay": truth[:, 5], "yaw": np.arctan2(truth[:, 3], truth[:, 2]),
                "yaw_rate": np.zeros(m), "speed": np.hypot(truth[:, 2], truth[:, 3]),
                "accel": np.zeros(m), "length": np.zeros(m, np.float32), "width": np.zeros(m, np.float32),
                "manoeuvre": np.full(m, int(Manoeuvre.CRUISE), np.int8),
            }, schema=GROUND_TRUTH_SCHEMA))

    scan_of_row = np.concatenate(row_scan)
    order = np.argsort(scan_of_row, kind="stable")
    radar = np.empty(len(scan_of_row), dtype=RADAR_DTYPE)
    radar["timestamp"] = scan_ts[scan_of_row[order]].astype(np.uint64)
    radar["sensor_id"] = scan_sensor[scan_of_row[order]]
    for key in ("range_sc", "azimuth_sc", "vr", "vr_compensated", "x_cc", "y_cc", "x_seq", "y_seq"):
        radar[key] = np.concatenate([c[key] for c in row_cols])[order]
    radar["rcs"] = rng.normal(5.0, 4.0, len(radar))
    radar["uuid"] = np.frombuffer(binascii.hexlify(rng.bytes(16 * len(radar))), dtype="S32")
    radar["track_id"] = np.concatenate(row_track)[order]
    radar["label_id"] = int(Label.CAR)
    odometry = np.zeros(len(odo_ts), dtype=ODOMETRY_DTYPE)
    odometry["timestamp"] = odo_ts.astype(np.uint64)

    counts = np.bincount(scan_of_row, minlength=len(scan_ts))
    scenes = _scenes_json(SEQUENCE, scan_ts, scan_sensor, counts, odo_index, odo_ts)
    data = out / layout.DATA_DIR
    _write_sequence(data / SEQUENCE, radar, odometry, scenes, CATEGORY)
    with open(data / layout.SEQUENCES_JSON, "w") as handle:
        json.dump({"n_sequences": 1, "sequences": {SEQUENCE: {
            "category": CATEGORY, "num_scenes": len(scan_ts), "duration": duration_us * 1e-6,
            "sensors": [f"radar_{k}" for k in sorted(layout.DEFAULT_MOUNTINGS)]}}}, handle)
    with open(data / layout.SENSORS_JSON, "w") as handle:
        json.dump({f"radar_{k}": dict(zip(("x", "y", "yaw"), v)) for k, v in layout.DEFAULT_MOUNTINGS.items()}, handle)
    truth_dir = out / layout.GROUND_TRUTH_DIR
    truth_dir.mkdir(parents=True)
    pq.write_table(pa.concat_tables(gt_tables), truth_dir / f"{SEQUENCE}.parquet")
    return out


def _convert(raw, dst, point_covariance: str):
    """The converter with the true noise and none of the terms for what a point target lacks.

    A point has no extent (no contour offset: ``extent=(0, 0)``), does not rotate
    (``yaw_rate_std=0``) and has no wheels or body spreading its Doppler values
    (``doppler_spread_std=0``: the sensor's Doppler noise alone).
    """
    return convert_dataset(raw, dst, window=WINDOW, noise=RadarNoise(), point_covariance=point_covariance,
                           extent=(0.0, 0.0), yaw_rate_std=0.0, doppler_spread_std=0.0)


def filter_consistency(clusters) -> dict:
    """Mean NEES and share inside the 95% interval of a correctly specified float64 CV filter.

    Every real step counts, the first of each window too: the filter restarts there from
    one measurement (a 30 m/s tangential velocity std, looser than the truth), but leaving
    out the first 10 steps of each window moved the mean NEES by less than 0.03 either
    way, so no steps are left out.
    """
    kf = KalmanFilter(ConstantVelocity(noise_std=PROCESS_NOISE_STD), initial_acceleration_std=PROCESS_NOISE_STD)
    metric = EstimationMetrics()
    steps = 0
    for batch in ClusterWindows(str(clusters), CATEGORY, window=WINDOW, batch_size=512, dtype=torch.float64):
        out = rollout(kf, batch).update(batch)
        metric.update(out)
        steps += int(out.get(keys.STEP_MASK).sum())
    result = metric.compute()
    return {"nees_mean": result["nees_mean"], "nees_inside_95": result["nees_inside_95"],
            "nees_not_positive_definite": result["nees_not_positive_definite"], "steps": steps}


@pytest.fixture(scope="module")
def point_targets(tmp_path_factory):
    """``get(detections, point_covariance)`` -> converted dataset; each written and converted once."""
    raw_roots, converted = {}, {}

    def get(detections: int, point_covariance: str = "fused"):
        if detections not in raw_roots:
            raw_roots[detections] = write_point_targets(tmp_path_factory.mktemp(f"points{detections}") / "raw", detections)
        key = (detections, point_covariance)
        if key not in converted:
            dst = raw_roots[detections].parent / f"clusters-{point_covariance}"
            manifest = _convert(raw_roots[detections], dst, point_covariance)
            assert manifest["targets"]["centroid"] == 0, "every step must have its ground truth"
            expected = len(layout.DEFAULT_MOUNTINGS) * TARGETS_PER_SENSOR * WINDOWS_PER_TRACK * WINDOW
            assert manifest["steps"] == expected, f"{manifest['steps']} steps, expected {expected}"
            converted[key] = dst
        return converted[key]

    return get


@pytest.mark.parametrize("detections", DETECTION_COUNTS, ids=[f"{b}-detections" for b in DETECTION_COUNTS])
def test_correct_filter_is_consistent_on_point_targets(point_targets, detections):
    start = time.perf_counter()
    clusters = point_targets(detections)
    result = filter_consistency(clusters)
    nees, inside = result["nees_mean"], result["nees_inside_95"]
    summary = (f"{detections} detections/scan: mean NEES {nees:.3f} (bounds {NEES_BOUNDS}), "
               f"{100 * inside:.1f}% inside the 95% interval (bounds {INSIDE_BOUNDS}), {result['steps']} steps, "
               f"{time.perf_counter() - start:.1f} s")
    print(summary)
    assert result["nees_not_positive_definite"] == 0, summary
    assert NEES_BOUNDS[0] <= nees <= NEES_BOUNDS[1], summary
    assert INSIDE_BOUNDS[0] <= inside <= INSIDE_BOUNDS[1], summary


def test_independent_points_are_overconfident(point_targets):
    """The naive fusion (every point's R as if the points were independent) over-counts."""
    result = filter_consistency(point_targets(6, "independent"))
    summary = (f"6 detections/scan, point_covariance='independent': mean NEES {result['nees_mean']:.3f}, "
               f"{100 * result['nees_inside_95']:.1f}% inside the 95% interval")
    print(summary)
    assert result["nees_mean"] > 1.25 * NEES_BOUNDS[1], summary
