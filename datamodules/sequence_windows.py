"""One sequence of a RadarScenes-layout dataset -> its windows of radar clusters (steps 1-6 of
:mod:`datamodules.convert`), as one Arrow table with its counts.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datamodules import geometry, layout, schema
from datamodules.radarscenes import RadarScenes, RadarScenesFormatError
from datamodules.conversion_inputs import (FINITE_COLUMNS, GROUND_TRUTH_CHECKS, ConvertOptions, check_inputs, sequence_splits,
                                          suspect_clusters)
from datamodules.selection import MAX_POINTS, doppler_velocity, select_points

WINDOW_ID_STRIDE = 1 << 24  # window_id = sequence_index * stride + window number in sequence
_READ_FIELDS = ("timestamp", "sensor_id", "range_sc", "azimuth_sc", "vr_compensated", "x_cc", "y_cc",
                "x_seq", "y_seq", "track_id", "label_id")
CENTROID_SPLITS = ("train", "validation", "test")  # the splits that targets="centroid" applies to
# Why a radar row is not kept, in the order the reasons are tried (each row counts once):
# nan: a non-finite value in a field read (the reader skips those rows); not_in_scene: no
# scene's radar_indices covers it; implausible: a value outside its physical bounds
# (RADAR_CHECKS); bad_odometry: its scan's odometry row is non-finite or implausible
# (ODOMETRY_CHECKS), so the scan cannot be placed; then the label and track reasons.
DROP_REASONS = ("nan", "not_in_scene", "implausible", "bad_odometry", "static", "other_label", "vehicle_without_track",
                "short_track_or_tail")


def _ground_truth(path, frame_tracks: np.ndarray):
    """Ground-truth rows of the given tracks, sorted by (track code, timestamp).

    Raises:
        RadarScenesFormatError: naming the file, field and row of a value of those tracks
            that fails :data:`GROUND_TRUTH_CHECKS` (non-finite or implausible).
    """
    table = pq.read_table(path, columns=["track_id", "timestamp", "x", "y", "vx", "vy", "ax", "ay", "manoeuvre"],
                          read_dictionary=["track_id"])
    tracks = table.column("track_id").combine_chunks()
    if not isinstance(tracks, pa.DictionaryArray):
        tracks = tracks.dictionary_encode()
    names = np.array(tracks.dictionary.to_pylist(), dtype="S") if len(tracks.dictionary) else np.zeros(0, "S1")
    top = max(len(frame_tracks) - 1, 0)
    name_code = np.minimum(np.searchsorted(frame_tracks, names), top)
    name_known = (frame_tracks[name_code] == names) if len(frame_tracks) else np.zeros(len(names), bool)
    indices = tracks.indices.to_numpy(zero_copy_only=False)
    code, known = name_code[indices], name_known[indices]
    cols = {k: table.column(k).to_numpy() for k in ("timestamp", "x", "y", "vx", "vy", "ax", "ay", "manoeuvre")}
    cols = {k: v[known] for k, v in cols.items()}
    code = code[known]
    for key, (test, expected) in GROUND_TRUTH_CHECKS.items():
        ok = test(cols[key])
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise RadarScenesFormatError(path, key, expected, f"row {int(np.flatnonzero(known)[i])}: {float(cols[key][i]):g}")
    order = np.lexsort((cols["timestamp"], code))
    return code[order], {k: v[order] for k, v in cols.items()}


def _interpolate_truth(gt_code, gt, step_code, step_time):
    """Linear interpolation of the ground truth at each step; ``found`` where bracketed."""
    n = len(step_code)
    state = np.zeros((n, 6))
    manoeuvre = np.full(n, -1, dtype=np.int8)
    if len(gt_code) == 0 or n == 0:
        return state, manoeuvre, np.zeros(n, bool)
    t0 = min(int(gt["timestamp"].min()), int(step_time.min()))
    gt_key = gt_code.astype(np.int64) * (1 << 40) + (gt["timestamp"] - t0)
    key = step_code.astype(np.int64) * (1 << 40) + (step_time - t0)
    hi = np.clip(np.searchsorted(gt_key, key, side="left"), 1, len(gt_key) - 1)
    lo = hi - 1
    exact = gt_key[np.minimum(hi, len(gt_key) - 1)] == key
    lo = np.where(exact, hi, lo)
    found = (gt_code[lo] == step_code) & (gt_code[hi] == step_code) & (gt_key[lo] <= key) & (key <= gt_key[hi])
    span = (gt["timestamp"][hi] - gt["timestamp"][lo]).astype(np.float64)
    w = np.where(span > 0, (step_time - gt["timestamp"][lo]) / np.where(span > 0, span, 1.0), 0.0)
    for j, k in enumerate(("x", "y", "vx", "vy", "ax", "ay")):
        state[:, j] = (1.0 - w) * gt[k][lo] + w * gt[k][hi]
    manoeuvre = np.where(found, np.where(w < 0.5, gt["manoeuvre"][lo], gt["manoeuvre"][hi]), -1).astype(np.int8)
    return state, manoeuvre, found


def convert_sequence(dataset: RadarScenes, name: str, sequence_index: int, options: ConvertOptions):
    """Convert one sequence into a table of windows and its counts.

    Returns:
        ``(table, stats)``; ``stats["points"]`` accounts for every radar row:
        ``read == kept + sum(dropped.values())``.
    """
    options.validate()
    # float32 as stored: only the few candidate rows are promoted to float64 below.
    seq = dataset.read_sequence(name, fields=_READ_FIELDS, float_dtype=np.float32)
    radar = seq.radar
    split = sequence_splits(dataset, options.test_from_validation)[name]
    usable, checked, notes = check_inputs(dataset, seq, name)
    label, track = radar["label_id"], radar["track_id"]
    vehicle = np.isin(label, np.array(options.labels, dtype=label.dtype))
    has_track = track != b""
    dropped = {
        "nan": seq.nan_rows, "not_in_scene": seq.unscened_rows, **checked,
        "static": int((usable & (label == int(layout.Label.STATIC))).sum()),
        "other_label": int((usable & ~vehicle & (label != int(layout.Label.STATIC))).sum()),
        "vehicle_without_track": int((usable & vehicle & ~has_track).sum()),
    }
    rows = np.flatnonzero(usable & vehicle & has_track)
    track_names, track_index = np.unique(track[rows], return_inverse=True)
    scene = seq.row_scene[rows]
    vr = radar["vr_compensated"][rows].astype(np.float64)
    order = np.lexsort((rows, vr, scene, track_index))
    rows, track_index, scene, vr = rows[order], track_index[order], scene[order], vr[order]
    radar = {key: (value[rows].astype(np.float64) if value.dtype.kind == "f" else value[rows])
             for key, value in radar.items() if key not in ("track_id", "timestamp")}
    label = radar["label_id"]
    rows = np.arange(len(rows))  # columns of `radar` are now the sorted candidate rows
    n_det = len(rows)
    cluster_key = track_index.astype(np.int64) * (len(seq.scenes) + 1) + scene
    new_cluster = np.r_[True, cluster_key[1:] != cluster_key[:-1]] if n_det else np.zeros(0, bool)
    starts = np.flatnonzero(new_cluster)
    counts = np.diff(np.r_[starts, n_det])
    n_clusters = len(starts)
    c_track, c_scene = track_index[starts], scene[starts]

    # Geometry of every candidate detection in the tracking frame.
    mounts = np.array([dataset.mountings[k] for k in sorted(dataset.mountings)])
    sensor = radar["sensor_id"][rows].astype(np.int64)
    phi = radar["azimuth_sc"][rows] + mounts[sensor - 1, 2]
    odo = seq.odometry
    oi = seq.scenes.odometry_index[c_scene]
    ego_x, ego_y, ego_yaw = odo["x_seq"][oi], odo["y_seq"][oi], odo["yaw_seq"][oi]
    if options.frame == "sequence":
        px, py = radar["x_seq"][rows], radar["y_seq"][rows]
        angle = phi + np.repeat(ego_yaw, counts)
    else:
        px, py = radar["x_cc"][rows], radar["y_cc"][rows]
        angle = phi
    suspect, suspect_notes = suspect_clusters(seq, track_names, usable & has_track, starts, c_track, c_scene, px, py,
                                               name)
    notes += suspect_notes
    noise = options.noise
    rng_ = radar["range_sc"][rows]
    azimuth_std = noise.azimuth_std(radar["azimuth_sc"][rows])
    pos_cov = geometry.polar_position_covariance(rng_, angle, noise.range_std, azimuth_std)

    # Selection, velocity, covariances.
    if n_clusters:
        fit = doppler_velocity(angle, vr, starts, counts, noise.doppler_std, noise.unobserved_velocity_std,
                               options.inflate_with_residuals, noise.observable_velocity_std,
                               spread_std=options.doppler_spread_std, angle_variance=azimuth_std**2)
        offsets, n_raw = select_points(counts)
    else:
        fit = None
        offsets, n_raw = np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    chosen = offsets >= 0
    index = np.where(chosen, starts[:, None] + offsets, 0)
    z = np.zeros((n_clusters, MAX_POINTS, 4))
    R = np.zeros((n_clusters, MAX_POINTS, 4, 4))
    z[:, :3, 0] = np.where(chosen, px[index], 0.0)
    z[:, :3, 1] = np.where(chosen, py[index], 0.0)
    for a, b, comp in ((0, 0, 0), (0, 1, 1), (1, 1, 2)):
        R[:, :3, a, b] = np.where(chosen, pos_cov[comp][index], 0.0)
    has_mean = n_raw > 1
    m = np.maximum(n_raw, 1)[:, None]
    slot = np.minimum(n_raw, 3)  # the mean goes right after the raw points
    cl = np.arange(n_clusters)
    mean_xy = z[:, :3, :2].sum(axis=1) / m
    # The mean's noise; the contour offset is common to the step's points, so it does not average out.
    mean_cov = R[:, :3, :2, :2].sum(axis=1) / (m * m)[:, :, None] + options.offset_variance * np.eye(2)
    z[cl[has_mean], slot[has_mean], :2] = mean_xy[has_mean]
    n_points = n_raw + has_mean
    point_mask = np.arange(MAX_POINTS)[None, :] < n_points[:, None]
    if n_clusters:
        mean_c = np.add.reduceat(np.cos(angle), starts)
        mean_s = np.add.reduceat(np.sin(angle), starts)
        norm = np.maximum(np.hypot(mean_c, mean_s), 1e-12)
        tangent = np.stack([-mean_s / norm, mean_c / norm], axis=1)  # across the sensor's line of sight
        rotation_var = (options.yaw_rate_std * np.add.reduceat(rng_, starts) / counts) ** 2
        vel_cov = fit.covariance + rotation_var[:, None, None] * tangent[:, :, None] * tangent[:, None, :]
        z[:, :, 2:] = np.where(point_mask[:, :, None], fit.velocity[:, None, :], 0.0)
    else:
        vel_cov = np.zeros((0, 2, 2))
    if options.point_covariance == "fused":
        # Every point carries b times the fused covariance: b updates with b R on z_1..z_b equal
        # one update with their average, which for [p_1, .., p_n, mean] is the mean point.
        b = n_points[:, None, None, None].astype(np.float64)
        R[:, :, :2, :2] = mean_cov[:, None] * b
        R[:, :, 2:, 2:] = vel_cov[:, None] * b
    else:
        R[cl[has_mean], slot[has_mean], :2, :2] = mean_cov[has_mean]
        R[:, :3, 0, 0] += np.where(chosen, options.offset_variance, 0.0)
        R[:, :3, 1, 1] += np.where(chosen, options.offset_variance, 0.0)
        R[:, :, 2:, 2:] = vel_cov[:, None]
    R[:, :, 1, 0] = R[:, :, 0, 1]
    # Unused slots get R = I so a batched Cholesky never meets a zero matrix.
    R[~point_mask] = np.eye(4)
    detection = _raw_detections(options, radar, rows, chosen, index, n_raw, counts, vr, rng_, azimuth_std, mounts, sensor,
                                (ego_x, ego_y, ego_yaw))

    # Targets: ground truth where it exists, else the centroid (position only).
    step_time = seq.scenes.timestamp[c_scene]
    target = np.zeros((n_clusters, 6))
    target_mask = np.zeros((n_clusters, 6), bool)
    source = np.full(n_clusters, schema.TARGET_CENTROID, np.int8)
    manoeuvre = np.full(n_clusters, -1, np.int8)
    found = np.zeros(n_clusters, bool)
    gt_path = dataset.ground_truth_path(name) if options.targets == "ground_truth" or split not in CENTROID_SPLITS else None
    if gt_path is not None and n_clusters:
        gt_code, gt = _ground_truth(gt_path, track_names)
        truth, manoeuvre, found = _interpolate_truth(gt_code, gt, c_track, step_time)
        if options.frame == "car":
            truth[:, 0], truth[:, 1] = geometry.sequence_to_car(truth[:, 0], truth[:, 1], ego_x, ego_y, ego_yaw)
            truth[:, 2], truth[:, 3] = geometry.rotate(truth[:, 2], truth[:, 3], -ego_yaw)
            truth[:, 4], truth[:, 5] = geometry.rotate(truth[:, 4], truth[:, 5], -ego_yaw)
        target[found] = truth[found]
        target_mask[found] = True
        source[found] = schema.TARGET_GROUND_TRUTH
    if n_clusters:
        centroid = np.stack([np.add.reduceat(px, starts), np.add.reduceat(py, starts)], axis=1) / counts[:, None]
        target[~found, :2] = centroid[~found]
        target_mask[~found, :2] = True
    if options.frame == "sequence":
        tcx, tcy = geometry.sequence_to_car(target[:, 0], target[:, 1], ego_x, ego_y, ego_yaw)
    else:
        tcx, tcy = target[:, 0], target[:, 1]
    target_range = np.hypot(tcx, tcy)

    # Windows of K consecutive steps of a track.
    K = options.window
    track_first = np.searchsorted(c_track, np.arange(len(track_names)))
    track_len = np.bincount(c_track, minlength=len(track_names))
    pos = np.arange(n_clusters) - track_first[c_track]
    if options.tail == "drop" and split not in options.pad_splits:
        n_win = track_len // K
    else:
        n_win = track_len // K + (track_len % K >= options.min_tail)
    win_track = np.repeat(np.arange(len(track_names)), n_win)
    win_in_track = np.arange(len(win_track)) - np.repeat(np.cumsum(n_win) - n_win, n_win)
    win_first = track_first[win_track] + win_in_track * K
    win_len = np.minimum(track_len[win_track] - win_in_track * K, K)
    keep = pos < n_win[c_track] * K if n_clusters else np.zeros(0, bool)
    keep_det = np.repeat(keep, counts)
    dropped["short_track_or_tail"] = int((~keep_det).sum())
    n_rows = len(win_track) * K
    row_step = np.tile(np.arange(K), len(win_track))
    row_win = np.repeat(np.arange(len(win_track)), K)
    real = row_step < win_len[row_win]
    src = np.where(real, win_first[row_win] + row_step, win_first[row_win] + win_len[row_win] - 1)
    src = src.astype(np.int64)

    def take(values, fill):
        out = values[src] if n_rows else values[:0]
        if n_rows and not real.all():
            out = out.copy()
            out[~real] = fill
        return out

    timestamp = step_time[src] if n_rows else np.zeros(0, np.int64)
    dt = np.zeros(n_rows, np.float64)
    if n_rows:
        dt[1:] = (timestamp[1:] - timestamp[:-1]) * 1e-6
        dt[(row_step == 0) | ~real] = 0.0
    eye = np.broadcast_to(np.eye(4), (MAX_POINTS, 4, 4))
    label_of_cluster = label[rows[starts]] if n_clusters else np.zeros(0, np.int8)
    sensor_of_cluster = radar["sensor_id"][rows[starts]] if n_clusters else np.zeros(0, np.int8)
    window_id = sequence_index * WINDOW_ID_STRIDE + row_win
    if len(win_track) >= WINDOW_ID_STRIDE:
        raise ValueError(f"{name}: {len(win_track)} windows exceed the window_id stride {WINDOW_ID_STRIDE}")
    track_str = track_names.astype(str) if len(track_names) else np.zeros(0, str)
    columns = {
        "window_id": window_id.astype(np.int64),
        "split": np.full(n_rows, split, dtype=object) if n_rows else [],
        "sequence": np.full(n_rows, name, dtype=object) if n_rows else [],
        "track_id": track_str[c_track[src]].astype(object) if n_rows else [],
        "step": row_step.astype(np.int32), "timestamp": timestamp.astype(np.int64), "dt": dt.astype(np.float32),
        "is_init": row_step == 0, "step_mask": real,
        "n_points": take(n_points, 0).astype(np.int8), "cluster_size": take(counts, 0).astype(np.int16),
        "z": take(z, 0.0).astype(np.float32), "R": take(R, eye).astype(np.float32),
        "point_mask": take(point_mask, False),
        "detection_z": take(detection["z"], 0.0).astype(np.float32),
        "detection_R": take(detection["R"], np.eye(3)).astype(np.float32),
        "detection_mask": take(detection["mask"], False), "sensor_pose": take(detection["pose"], 0.0).astype(np.float32),
        "target_state": take(target, 0.0).astype(np.float32),
        "target_mask": take(target_mask, False), "target_range": take(target_range, 0.0).astype(np.float32),
        "target_source": take(source, schema.TARGET_NONE), "manoeuvre": take(manoeuvre, -1),
        "velocity_rank": take(fit.rank if fit else np.zeros(0, np.int8), 0),
        "sensor_id": take(sensor_of_cluster, 0).astype(np.int8), "label_id": take(label_of_cluster, -1).astype(np.int8),
        "ego_x": take(ego_x, np.nan), "ego_y": take(ego_y, np.nan), "ego_yaw": take(ego_yaw, np.nan).astype(np.float32),
        "ego_speed": take(odo["vx"][oi], np.nan).astype(np.float32),
        "ego_yaw_rate": take(odo["yaw_rate"][oi], np.nan).astype(np.float32),
    }
    for key in FINITE_COLUMNS:  # every input was checked: a non-finite output is a bug here
        if n_rows and not np.isfinite(np.asarray(columns[key])[real]).all():
            raise RuntimeError(f"{name}: column {key!r} has a non-finite value on a real step although every input "
                               "passed its checks; a bug in datamodules.convert")
    kept = int(keep_det.sum())
    stats = {
        "sequence": name, "split": split, "sequence_index": sequence_index,
        "points": {"read": seq.rows_total, "kept": kept, "dropped": dropped,
                   "selected": int(n_points[keep].sum()) if n_clusters else 0},
        "tracks": {"vehicle_tracks": int(len(track_names)), "with_windows": int((n_win > 0).sum())},
        "clusters": {"all": int(n_clusters), "in_windows": int(keep.sum()), "suspect": suspect},
        "windows": int(len(win_track)), "steps": int(real.sum()), "padded_steps": int((~real).sum()),
        "targets": {"ground_truth": int((found & keep).sum()), "centroid": int((~found & keep).sum())},
        "notes": notes,
    }
    table = schema.build_table(columns, metadata={
        b"kalmanbench.stats": json.dumps(stats).encode(),
        b"kalmanbench.params": options.fingerprint().encode(),
    })
    return table, stats


def _raw_detections(options: ConvertOptions, radar: dict, rows, chosen, index, n_raw, counts, vr, range_, azimuth_std,
                    mounts, sensor, ego) -> dict:
    """The selected raw points as radar detections: ``z = (range, azimuth, compensated Doppler)``
    in the detecting sensor's frame, that sensor's pose in the tracking frame, and ``R``.

    ``R`` is diagonal: the sensor's range and azimuth noise plus the contour offset (the
    detections lie on the visible contour, not at the centre), and the Doppler noise plus the
    cluster's Doppler spread (wheels, rotation). The offset is common to the step's b points:
    with ``point_covariance="fused"`` each carries b times its share, so the b sequential
    updates count it once (``"independent"``: once per point, the naive reading).
    """
    n_clusters = len(chosen)
    z = np.zeros((n_clusters, MAX_POINTS, 3))
    R = np.broadcast_to(np.eye(3), (n_clusters, MAX_POINTS, 3, 3)).copy()
    pose = np.zeros((n_clusters, MAX_POINTS, 3))
    mask = np.zeros((n_clusters, MAX_POINTS), bool)
    if n_clusters == 0:
        return {"z": z, "R": R, "pose": pose, "mask": mask}
    mount = mounts[sensor - 1]  # [detections, 3]: x, y, yaw in the car frame
    if options.frame == "sequence":  # the sensor's pose moves with the car
        ego_x, ego_y, ego_yaw = (np.repeat(e, counts) for e in ego)
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        sensor_pose = np.stack([ego_x + c * mount[:, 0] - s * mount[:, 1], ego_y + s * mount[:, 0] + c * mount[:, 1],
                                geometry.wrap_angle(ego_yaw + mount[:, 2])], -1)
    else:
        sensor_pose = mount
    raw = np.stack([range_, radar["azimuth_sc"][rows], vr], -1)
    share = (n_raw if options.point_covariance == "fused" else np.ones_like(n_raw)).astype(np.float64)[:, None]
    variance = np.stack([
        np.broadcast_to(options.noise.range_std**2 + share * options.offset_variance, index.shape),
        azimuth_std[index] ** 2 + share * options.offset_variance / np.maximum(range_[index], 0.1) ** 2,
        np.full(index.shape, options.noise.doppler_std**2 + options.doppler_spread_std**2),
    ], -1)
    slots = slice(0, chosen.shape[1])
    mask[:, slots] = chosen
    z[:, slots] = np.where(chosen[..., None], raw[index], 0.0)
    pose[:, slots] = np.where(chosen[..., None], sensor_pose[index], 0.0)
    R[:, slots] = np.where(chosen[..., None, None], variance[..., :, None] * np.eye(3), np.eye(3))
    return {"z": z, "R": R, "pose": pose, "mask": mask}
