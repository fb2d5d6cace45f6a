"""RadarScenes layout -> Parquet windows of radar clusters, following the paper's protocol.

Per sequence (in parallel over sequences, one sequence in memory per worker):

1. read and validate it (:mod:`datamodules.radarscenes`); NaN rows are counted; every
   value used is checked against its physical bounds (:data:`RADAR_CHECKS`,
   :data:`ODOMETRY_CHECKS`, :data:`GROUND_TRUTH_CHECKS`; bounds in
   :mod:`datamodules.layout`): an implausible detection, and every detection of a scan
   whose odometry is non-finite or implausible, is dropped and counted (``implausible``,
   ``bad_odometry``) with a warning naming the first; bad ground truth is an error;
2. keep detections labelled CAR, LARGE_VEHICLE, TRUCK or BUS that carry a track_id;
3. a cluster = one track in one scan (scene); sort by track, scan, compensated Doppler;
   clusters that look like two objects sharing a track_id (:data:`SUSPECT_REASONS`) are
   counted and warned about, not changed;
4. per cluster: the b-point selection and the robust Doppler velocity fit with its
   covariance (:mod:`datamodules.selection`); the step's fused measurement (mean of the
   raw points, the fitted velocity) and its covariance: polar sensor noise, the contour
   offset, the rotation term; by default each of the b points carries b times it, so the
   b sequential updates count the step's information once (``point_covariance``); beside
   it, the selected raw points as radar detections (range, azimuth, compensated Doppler,
   the sensor's pose, their noise: ``detection_*`` columns, :func:`_raw_detections`);
5. targets from the simulator's ground truth where it exists (linear interpolation of
   the 100 Hz samples at the scan timestamp), else the cluster centroid (position only);
   ``targets="centroid"`` uses the centroid on train and validation even where truth exists;
6. windows of K consecutive scans of a track; a shorter tail is dropped (``tail="drop"``)
   or padded to K with ``step_mask = False`` (``tail="pad"``, if >= ``min_tail`` steps);
   ``pad_splits`` pads the tails of those splits whatever ``tail`` says (the study pads
   its held-out splits, so their short tracks and tails count, and trains on whole windows).

A sequence's split is its sequences.json category. A real RadarScenes copy has only
``train`` and ``validation``: with ``test_from_validation`` the held-out ``test`` split is
made from every other validation sequence in natural name order (the 2nd, 4th, ...;
``sequence_2`` before ``sequence_10``), the others stay ``validation``
(:func:`sequence_splits`).

Each sequence becomes ``<dst>/<split>/<sequence>.parquet``, written under a temporary
name and renamed; its counts and the conversion parameters ride in the file's metadata,
so a finished file is self-describing and a rerun skips it. ``manifest.json`` is written
(also atomically) once every sequence is done. A conversion holds ``<dst>/.convert.lock``
(:data:`LOCK_NAME`) throughout: a second one into the same folder is an error.

Example:
    >>> import tempfile
    >>> from datamodules.simulate import simulate_dataset
    >>> tmp = tempfile.mkdtemp()
    >>> manifest = convert_dataset(simulate_dataset(tmp + "/sim", "smoke"), tmp + "/clusters", window=20)
    >>> manifest["points"]["read"] == manifest["points"]["kept"] + sum(manifest["points"]["dropped"].values())
    True
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from datamodules import files, geometry, layout, schema
from datamodules.layout import RadarNoise
from datamodules.radarscenes import RadarScenes, RadarScenesFormatError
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
# Clusters (one track_id in one scan) that look like two objects sharing a track_id; counted
# in the manifest (clusters.suspect) and warned about, kept unchanged.
SUSPECT_REASONS = ("mixed_labels", "spread")
LOCK_NAME = ".convert.lock"  # in DST while a conversion runs (an OS lock: a killed run leaves none held)


def _within(bound: float):
    return lambda v: np.abs(v) < bound


_COORDINATE = (_within(layout.MAX_COORDINATE_M), f"finite, |value| < {layout.MAX_COORDINATE_M:g} m")
# field -> (test of the values, what was expected): every value the conversion uses must pass
# (NaN and inf fail every test). Bounds: datamodules.layout.
RADAR_CHECKS = {
    "range_sc": (lambda v: (v > 0) & (v < layout.MAX_RANGE_M), f"finite, 0 < range_sc < {layout.MAX_RANGE_M:g} m"),
    "azimuth_sc": (lambda v: np.abs(v) <= layout.MAX_AZIMUTH_RAD, "finite, |azimuth_sc| <= pi rad"),
    "vr_compensated": (_within(layout.MAX_SPEED_M_S), f"finite, |vr_compensated| < {layout.MAX_SPEED_M_S:g} m/s"),
    "x_cc": _COORDINATE, "y_cc": _COORDINATE, "x_seq": _COORDINATE, "y_seq": _COORDINATE,
}
ODOMETRY_CHECKS = {
    "x_seq": _COORDINATE, "y_seq": _COORDINATE,
    "yaw_seq": (_within(layout.MAX_YAW_RAD), f"finite, |yaw_seq| < {layout.MAX_YAW_RAD:g} rad"),
    "vx": (_within(layout.MAX_SPEED_M_S), f"finite, |vx| < {layout.MAX_SPEED_M_S:g} m/s"),
    "yaw_rate": (_within(layout.MAX_YAW_RATE_RAD_S), f"finite, |yaw_rate| < {layout.MAX_YAW_RATE_RAD_S:g} rad/s"),
}
_SPEED = (_within(layout.MAX_SPEED_M_S), f"finite, |value| < {layout.MAX_SPEED_M_S:g} m/s")
_ACCELERATION = (_within(layout.MAX_ACCELERATION_M_S2), f"finite, |value| < {layout.MAX_ACCELERATION_M_S2:g} m/s^2")
GROUND_TRUTH_CHECKS = {"x": _COORDINATE, "y": _COORDINATE, "vx": _SPEED, "vy": _SPEED, "ax": _ACCELERATION,
                       "ay": _ACCELERATION}
# Columns that must be finite on every real step of a written file (padded steps carry NaN ego fields).
_FINITE_COLUMNS = ("z", "R", "detection_z", "detection_R", "sensor_pose", "target_state", "target_range", "dt", "ego_x",
                   "ego_y", "ego_yaw", "ego_speed", "ego_yaw_rate")


@dataclass(frozen=True)
class ConvertOptions:
    """Parameters of a conversion (all recorded in the manifest and each file)."""

    window: int = 100
    frame: str = "sequence"
    tail: str = "drop"
    min_tail: int = 10
    labels: tuple[int, ...] = tuple(int(label) for label in layout.ROAD_VEHICLE_LABELS)
    noise: RadarNoise = field(default_factory=RadarNoise)
    inflate_with_residuals: bool = True
    # How the b points of a step share its information. "fused": the step is ONE fused
    # measurement (the mean of its raw points and the cluster's Doppler velocity, with their
    # covariance R_fused); each of the b points gets R_j = b * R_fused, so the b sequential
    # updates together equal that one update. "independent": each point is treated as an
    # independent measurement (its own polar R, the cluster's velocity covariance on every
    # point), which counts the step's information b times over (the naive reading).
    point_covariance: str = "fused"
    # A rotating body's Doppler profile is that of a translation by v_c + omega x (s - c)
    # (s: sensor, c: centre), so the fitted velocity errs by omega * range across the line
    # of sight. That error enters the tangential variance as (yaw_rate_std * range)^2.
    # Default: the 95th percentile of |yaw rate| of the moving vehicles in the simulated
    # training traffic (0.2-0.35 rad/s; their rms is 0.09-0.16, the eight drive's 0.56).
    yaw_rate_std: float = 0.3
    # A vehicle's detections scatter in Doppler about its body velocity (wheels spin, the
    # body turns). Clusters too small for their residuals to show it (fewer than two residual
    # degrees of freedom) get this std (m/s) as their Doppler noise. Default: the rms radial
    # error of single-detection fits in the simulated training traffic (1.5-1.7 m/s).
    doppler_spread_std: float = 1.5
    # Detections lie on the object's visible contour, not at its centre (the target). The
    # offset is modelled as noise common to the step's points, of the size of a point
    # uniformly on the contour of a (length, width) rectangle; (0, 0) disables it.
    extent: tuple[float, float] = (4.5, 1.8)
    # Which targets train and validation carry: "ground_truth" (the object's centre, where
    # the source has it) or "centroid" (the cluster's mean detection, position only, as real
    # RadarScenes allows). Other splits (the test drives) keep their ground truth.
    targets: str = "ground_truth"
    # Splits whose last window shorter than K is padded (as with tail="pad", if it has at
    # least min_tail steps) whatever `tail` says: the study keeps the short tracks and tails
    # of what it evaluates on, and trains on whole windows.
    pad_splits: tuple[str, ...] = ()
    # A source without test sequences (real RadarScenes): every other validation sequence in
    # natural name order (the 2nd, 4th, ...) becomes the test split (see sequence_splits).
    test_from_validation: bool = False

    @property
    def offset_variance(self) -> float:
        """Per-axis variance (m²) of a contour point's offset from the centre: for a point
        uniformly on the perimeter of an L x W rectangle, E|d|² = (L (L²/12 + W²/4) +
        W (W²/12 + L²/4)) / (L + W), shared equally by the two axes."""
        length, width = self.extent
        if length + width == 0:
            return 0.0
        mean_square = (length * (length**2 / 12 + width**2 / 4) + width * (width**2 / 12 + length**2 / 4)) / (length + width)
        return mean_square / 2

    def validate(self):
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if self.frame not in ("sequence", "car"):
            raise ValueError(f"frame must be 'sequence' or 'car', got {self.frame!r}")
        if self.tail not in ("drop", "pad"):
            raise ValueError(f"tail must be 'drop' or 'pad', got {self.tail!r}")
        if self.point_covariance not in ("fused", "independent"):
            raise ValueError(f"point_covariance must be 'fused' or 'independent', got {self.point_covariance!r}")
        if self.targets not in ("ground_truth", "centroid"):
            raise ValueError(f"targets must be 'ground_truth' or 'centroid', got {self.targets!r}")
        if self.yaw_rate_std < 0:
            raise ValueError(f"yaw_rate_std must be >= 0, got {self.yaw_rate_std}")
        if self.doppler_spread_std < 0:
            raise ValueError(f"doppler_spread_std must be >= 0, got {self.doppler_spread_std}")
        if len(self.extent) != 2 or min(self.extent) < 0:
            raise ValueError(f"extent must be (length, width) >= 0 in metres, got {self.extent}")
        if not 1 <= self.min_tail <= self.window:
            raise ValueError(f"min_tail must be within 1..window, got {self.min_tail}")
        unknown = [split for split in self.pad_splits if split not in schema.SPLITS]
        if isinstance(self.pad_splits, str) or unknown:
            raise ValueError(f"pad_splits must be a tuple of split names {list(schema.SPLITS)}, got {self.pad_splits!r}")

    def to_dict(self) -> dict:
        out = asdict(self)
        out["noise"] = self.noise.to_dict()
        out["labels"] = list(self.labels)
        out["extent"] = list(self.extent)
        out["pad_splits"] = list(self.pad_splits)
        return out

    def fingerprint(self) -> str:
        text = json.dumps({"schema_version": schema.SCHEMA_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def split_of(category: str) -> str:
    """The Parquet split of a sequences.json category (one of layout.SEQUENCE_CATEGORIES: its own name)."""
    return "".join(ch if ch.isalnum() or ch in "_-" else "_" for ch in category) or "unknown"


def sequence_splits(dataset: RadarScenes, test_from_validation: bool = False) -> dict[str, str]:
    """The split of every sequence of ``dataset``: its category's (:func:`split_of`).

    With ``test_from_validation`` (a source without test sequences, as real RadarScenes):
    the validation sequences in natural name order alternate, the 1st, 3rd, ... staying
    ``validation`` and the 2nd, 4th, ... becoming ``test``, so the two are disjoint by
    sequence and the rule depends on the names alone (a ``sequences=`` subset converts
    each sequence into the same split as the whole source does).

    Raises:
        ValueError: ``test_from_validation`` and the source has test sequences already, or
            fewer than two validation sequences (one could not be both).
    """
    splits = {name: split_of(category) for name, category in dataset.sequences.items()}
    if not test_from_validation:
        return splits
    if "test" in splits.values():
        raise ValueError(f"{dataset.root / layout.SEQUENCES_JSON}: has test sequences already; "
                         "test_from_validation is for a source without them (real RadarScenes)")
    validation = dataset.sequence_names(["validation"])
    if len(validation) < 2:
        raise ValueError(f"{dataset.root / layout.SEQUENCES_JSON}: test_from_validation needs at least two validation "
                         f"sequences to split into validation and test, found {validation}")
    splits.update({name: "test" for name in validation[1::2]})
    return splits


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


def _first_failure(values: np.ndarray, ok: np.ndarray, rows=None):
    """``(row, value)`` of the first failing entry (``rows``: the entries' row numbers)."""
    i = int(np.flatnonzero(~ok)[0])
    return (int(i if rows is None else rows[i]), float(values[i]))


def _check_inputs(dataset: RadarScenes, seq, name: str) -> tuple[np.ndarray, dict, list[str]]:
    """Which of the sequence's (finite, scened) radar rows the conversion may use.

    A row fails if a value of it fails :data:`RADAR_CHECKS` or its sensor_id has no
    mounting (``implausible``), or if its scan's odometry row fails :data:`ODOMETRY_CHECKS`
    (``bad_odometry``: every detection of that scan, whatever its label, since the scan
    cannot be placed). Returns ``(usable, counts, notes)``: the mask over the rows, the two
    counts, and one line per reason naming the file, field, row and value of the first.
    """
    radar, h5_path = seq.radar, seq.path / layout.RADAR_H5
    usable = np.ones(len(radar["timestamp"]), bool)
    failed, first = {}, None
    checks = dict(RADAR_CHECKS)
    known_sensors = np.array(sorted(dataset.mountings), dtype=np.int64)
    checks["sensor_id"] = (lambda v: np.isin(v.astype(np.int64), known_sensors),
                           f"a sensor id with a mounting ({known_sensors.tolist()})")
    for key, (test, expected) in checks.items():
        if key not in radar:
            continue
        ok = test(radar[key])
        if ok.all():
            continue
        failed[key] = int((~ok).sum())
        position, value = _first_failure(radar[key], ok)
        if first is None or seq.file_row(position) < first[0]:
            first = (seq.file_row(position), key, value, expected)
        usable &= ok
    notes = []
    implausible = int((~usable).sum())
    if implausible:
        row, key, value, expected = first
        notes.append(f"{name}: {implausible} radar detections dropped as implausible "
                     f"({', '.join(f'{k}: {v}' for k, v in failed.items())}); first: {h5_path} field "
                     f"'radar_data/{key}' row {row} = {value:g}, expected {expected}")
    odometry, used = seq.odometry, seq.scenes.odometry_index
    scan_ok = np.ones(len(used), bool)
    first = None
    for key, (test, expected) in ODOMETRY_CHECKS.items():
        ok = test(odometry[key][used])
        if ok.all():
            continue
        row, value = _first_failure(odometry[key][used], ok, used)
        if first is None or row < first[0]:
            first = (row, key, value, expected)
        scan_ok &= ok
    row_ok = scan_ok[seq.row_scene]
    bad_odometry = int((usable & ~row_ok).sum())
    if bad_odometry:  # a bad row that no detection needs changes nothing
        row, key, value, expected = first
        notes.append(f"{name}: {bad_odometry} radar detections of {int((~scan_ok).sum())} scans dropped for their "
                     f"odometry; first: {h5_path} field 'odometry/{key}' row {row} = {value:g}, expected {expected}")
    return usable & row_ok, {"implausible": implausible, "bad_odometry": bad_odometry}, notes


def _suspect_clusters(seq, track_names, usable_tracked, starts, c_track, c_scene, px, py, name) -> tuple[dict, list[str]]:
    """Clusters that look like two objects sharing a track_id (see :data:`SUSPECT_REASONS`).

    ``mixed_labels``: the track_id's detections in that scan (of any label) carry more than
    one label_id; ``spread``: the cluster's detections spread wider (the diagonal of their
    bounding box) than :data:`~datamodules.layout.MAX_CLUSTER_SPREAD_M`.
    """
    n_clusters = len(starts)
    counts = {reason: 0 for reason in SUSPECT_REASONS}
    if n_clusters == 0:
        return counts, []
    n_scenes = len(seq.scenes) + 1
    rows = np.flatnonzero(usable_tracked)
    names, code = np.unique(seq.radar["track_id"][rows], return_inverse=True)
    key = code.astype(np.int64) * n_scenes + seq.row_scene[rows]
    order = np.argsort(key, kind="stable")
    key, label = key[order], seq.radar["label_id"][rows][order]
    first_of = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    mixed_keys = key[first_of][np.minimum.reduceat(label, first_of) != np.maximum.reduceat(label, first_of)]
    cluster_key = np.searchsorted(names, track_names[c_track]).astype(np.int64) * n_scenes + c_scene
    mixed = np.isin(cluster_key, mixed_keys)
    spread = np.hypot(np.maximum.reduceat(px, starts) - np.minimum.reduceat(px, starts),
                      np.maximum.reduceat(py, starts) - np.minimum.reduceat(py, starts))
    wide = spread > layout.MAX_CLUSTER_SPREAD_M
    counts = {"mixed_labels": int(mixed.sum()), "spread": int(wide.sum())}
    notes = []
    if mixed.any():
        i = int(np.flatnonzero(mixed)[0])
        in_scan = key == cluster_key[i]
        notes.append(f"{name}: {counts['mixed_labels']} clusters whose track_id carries detections of more than one "
                     f"label_id in one scan (first: track_id {track_names[c_track[i]].decode(errors='replace')!r} at "
                     f"timestamp {int(seq.scenes.timestamp[c_scene[i]])}, label_ids {sorted(set(label[in_scan].tolist()))}): "
                     "two objects sharing a track_id? kept unchanged")
    if wide.any():
        i = int(np.flatnonzero(wide)[0])
        notes.append(f"{name}: {counts['spread']} clusters spread wider than {layout.MAX_CLUSTER_SPREAD_M:g} m (first: "
                     f"track_id {track_names[c_track[i]].decode(errors='replace')!r} at timestamp "
                     f"{int(seq.scenes.timestamp[c_scene[i]])}, {spread[i]:.1f} m): two objects sharing a track_id? "
                     "kept unchanged")
    return counts, notes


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
    usable, checked, notes = _check_inputs(dataset, seq, name)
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
    suspect, suspect_notes = _suspect_clusters(seq, track_names, usable & has_track, starts, c_track, c_scene, px, py,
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
    for key in _FINITE_COLUMNS:  # every input was checked: a non-finite output is a bug here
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


def _sequence_file(dst: Path, split: str, name: str) -> Path:
    return dst / split / f"{name}.parquet"


def _finished_stats(path: Path, fingerprint: str):
    """Stats of a finished file, or an error if it was made with other parameters."""
    try:
        metadata = pq.read_schema(path).metadata or {}
    except Exception as err:  # a finished file that cannot be read was damaged after the fact
        raise RadarScenesFormatError(path, "<file>", "a readable Parquet file from an earlier run", str(err)) from err
    if metadata.get(b"kalmanbench.params", b"").decode() != fingerprint:
        raise ValueError(f"{path}: converted with other parameters (fingerprint "
                         f"{metadata.get(b'kalmanbench.params', b'?').decode()} != {fingerprint}); use a new DST")
    return json.loads(metadata[b"kalmanbench.stats"])


def _convert_one(job):
    root, gt_dir, dst, name, index, options = job
    dataset = RadarScenes(root, ground_truth_dir=gt_dir)
    split = sequence_splits(dataset, options.test_from_validation)[name]
    path = _sequence_file(Path(dst), split, name)
    if path.is_file():
        return _finished_stats(path, options.fingerprint())
    table, stats = convert_sequence(dataset, name, index, options)
    files.make_output_dir(path.parent, "split folder")
    tmp = files.temporary_path(path)
    pq.write_table(table, tmp, row_group_size=max(options.window, 1) * 2048)
    os.replace(tmp, path)
    return stats


def _noise_for(dataset: RadarScenes, options: ConvertOptions, noise_given: bool) -> tuple[ConvertOptions, str]:
    if noise_given:
        return options, "options"
    if dataset.ground_truth_dir is not None:
        meta_path = dataset.ground_truth_dir / layout.SIMULATION_JSON
        if meta_path.is_file():
            noise = json.loads(meta_path.read_text()).get("noise")
            if noise:
                return replace(options, noise=RadarNoise.from_dict(noise)), str(meta_path)
    return options, "default"


def convert_dataset(src, dst, window: int = 100, workers: int = 1, frame: str = "sequence", tail: str = "drop",
                    min_tail: int = 10, noise: RadarNoise | None = None, point_covariance: str = "fused",
                    inflate_with_residuals: bool = True, yaw_rate_std: float = ConvertOptions.yaw_rate_std,
                    doppler_spread_std: float = ConvertOptions.doppler_spread_std,
                    extent: tuple[float, float] = ConvertOptions.extent, targets: str = "ground_truth", sequences=None,
                    ground_truth_dir=None, progress: bool = False, pad_splits=(), test_from_validation: bool = False) -> dict:
    """Convert a RadarScenes-layout dataset to Parquet windows; returns the manifest.

    Resumable: finished sequence files are skipped (their counts are read back), so an
    interrupted run rerun with the same parameters gives the same dataset.

    Args:
        src: dataset root (folder with sequences.json, or its parent).
        dst: output folder.
        window: K, steps per window.
        workers: processes converting sequences in parallel.
        frame: ``sequence`` (default) or ``car`` tracking frame.
        tail: ``drop`` or ``pad`` a track's last window shorter than K.
        min_tail: with ``pad``, the fewest steps a padded window may have.
        noise: radar noise for R; default: the simulator's recorded noise if ``src`` is
            simulated, else :class:`~datamodules.layout.RadarNoise` defaults.
        point_covariance: ``fused`` (the b points of a step carry one fused measurement's
            information) or ``independent`` (the naive fusion; see :class:`ConvertOptions`).
        yaw_rate_std: prior std of a target's yaw rate (rad/s) for the rotation term of
            the velocity covariance (see :class:`ConvertOptions`); 0 disables it.
        extent: ``(length, width)`` (m) of the objects, for the contour-offset term of the
            position covariance (see :class:`ConvertOptions`); ``(0, 0)`` disables it.
        doppler_spread_std: Doppler noise floor (m/s) of clusters too small to show their
            spread (see :class:`ConvertOptions`); 0 uses the sensor's Doppler noise alone.
        targets: ``ground_truth`` or ``centroid`` targets on train, validation and test.
        sequences: restrict to these sequence names (default all).
        progress: show a progress bar over the sequences.
        pad_splits: splits whose short tails are padded whatever ``tail`` says (see
            :class:`ConvertOptions`).
        test_from_validation: for a source without test sequences, make the test split from
            every other validation sequence (:func:`sequence_splits`).

    Example:
        >>> manifest = convert_dataset("RadarScenes", "clusters", workers=2)  # doctest: +SKIP
    """
    dataset = RadarScenes(src, ground_truth_dir=ground_truth_dir)
    options = ConvertOptions(window=window, frame=frame, tail=tail, min_tail=min_tail, noise=noise or RadarNoise(),
                             inflate_with_residuals=inflate_with_residuals, point_covariance=point_covariance,
                             yaw_rate_std=yaw_rate_std, doppler_spread_std=doppler_spread_std, extent=tuple(extent),
                             targets=targets, pad_splits=tuple(pad_splits), test_from_validation=test_from_validation)
    options.validate()
    sequence_splits(dataset, test_from_validation)  # a source that cannot be split fails before any work
    options, noise_source = _noise_for(dataset, options, noise is not None)
    if noise_source == "default":
        warnings.warn(f"{dataset.root}: no {layout.SIMULATION_JSON} and no noise given: R uses the simulator's default "
                      f"radar noise {options.noise.to_dict()}; pass the sensor's own (kalmanbench data convert "
                      "--range-std/--azimuth-std-*/--doppler-std)", UserWarning, stacklevel=2)
    dst = files.make_output_dir(dst, "conversion's output folder")
    with files.exclusive_lock(dst, LOCK_NAME, "conversion") as locked:
        # Leftovers of a crashed run never looked finished. Holding the lock, no other
        # conversion can be writing here, so every temporary is stale; without one (a
        # filesystem without locks) only those of dead processes are.
        for pattern in ("*/.*.parquet.tmp-*", ".manifest.json.tmp-*"):
            files.remove_stale_temporaries(dst, pattern, every=locked)
        manifest = _convert_locked(dataset, dst, options, noise_source, sequences, workers, progress)
    for stats in manifest["sequences"]:
        for note in stats.get("notes", ()):
            warnings.warn(note, UserWarning, stacklevel=2)
    return manifest


def _convert_locked(dataset: RadarScenes, dst: Path, options: ConvertOptions, noise_source: str, sequences, workers: int,
                    progress: bool) -> dict:
    all_names = dataset.sequence_names()
    names = all_names if sequences is None else [n for n in all_names if n in set(sequences)]
    missing = set(sequences or ()) - set(all_names)
    if missing:
        raise KeyError(f"{dataset.root / layout.SEQUENCES_JSON}: no sequences {sorted(missing)}")
    gt_dir = str(dataset.ground_truth_dir) if dataset.ground_truth_dir else None
    from tqdm.auto import tqdm

    def bar(items):
        return tqdm(items, total=len(names), desc="converting", unit="sequence", disable=not progress)

    jobs = [(str(dataset.root), gt_dir, str(dst), n, all_names.index(n), options) for n in names]
    if workers > 1 and len(jobs) > 1:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            results = list(bar(pool.imap_unordered(_convert_one, jobs, chunksize=1)))
    else:
        results = [_convert_one(job) for job in bar(jobs)]
    results.sort(key=lambda s: s["sequence_index"])
    manifest = _manifest(dataset, options, noise_source, results)
    tmp = files.temporary_path(dst / "manifest.json")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, dst / "manifest.json")
    return manifest


def _manifest(dataset: RadarScenes, options: ConvertOptions, noise_source: str, results: list[dict]) -> dict:
    def total(path):
        out = 0
        for r in results:
            value = r
            for depth, key in enumerate(path):  # a file finished by an earlier version may lack a newer count: 0
                value = value.get(key, 0 if depth == len(path) - 1 else {})
            out += value
        return out

    splits: dict[str, dict] = {}
    for r in results:
        entry = splits.setdefault(r["split"], {"sequences": [], "windows": 0, "steps": 0, "points_kept": 0,
                                               "clusters": 0, "clusters_in_windows": 0})
        entry["sequences"].append(r["sequence"])
        entry["windows"] += r["windows"]
        entry["steps"] += r["steps"]
        entry["points_kept"] += r["points"]["kept"]
        entry["clusters"] += r.get("clusters", {}).get("all", 0)  # every vehicle cluster (track, scan)
        entry["clusters_in_windows"] += r.get("clusters", {}).get("in_windows", 0)
    return {
        "schema_version": schema.SCHEMA_VERSION,
        "source": str(dataset.root),
        "mountings": {str(k): list(v) for k, v in dataset.mountings.items()},
        "mounting_source": dataset.mounting_source,
        "parameters": {**options.to_dict(), "points_per_step": MAX_POINTS, "noise_source": noise_source,
                       "fingerprint": options.fingerprint(), "window_id": f"sequence_index * {WINDOW_ID_STRIDE} + n"},
        "points": {
            "read": total(("points", "read")), "kept": total(("points", "kept")),
            "selected": total(("points", "selected")),
            "dropped": {reason: total(("points", "dropped", reason)) for reason in DROP_REASONS},
        },
        "tracks": {"vehicle_tracks": total(("tracks", "vehicle_tracks")), "with_windows": total(("tracks", "with_windows"))},
        "clusters": {"all": total(("clusters", "all")), "in_windows": total(("clusters", "in_windows")),
                     "suspect": {reason: total(("clusters", "suspect", reason)) for reason in SUSPECT_REASONS}},
        "windows": total(("windows",)), "steps": total(("steps",)), "padded_steps": total(("padded_steps",)),
        "targets": {"ground_truth": total(("targets", "ground_truth")), "centroid": total(("targets", "centroid"))},
        "splits": splits,
        "sequences": results,
    }
