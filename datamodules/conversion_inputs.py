"""What a conversion is given: its options (:class:`ConvertOptions`), the split of each
sequence, and the checks of every value it reads against its physical bounds
(:data:`RADAR_CHECKS`, :data:`ODOMETRY_CHECKS`, :data:`GROUND_TRUTH_CHECKS`; the bounds are in
:mod:`datamodules.layout`).

Example:
    >>> ConvertOptions(window=50).validate()
    >>> test, expected = RADAR_CHECKS["range_sc"]
    >>> test(np.array([20.0, -1.0, np.nan])).tolist(), expected
    ([True, False, False], 'finite, 0 < range_sc < 1000 m')
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np

from datamodules import layout, schema
from datamodules.layout import RadarNoise
from datamodules.radarscenes import RadarScenes

# Clusters (one track_id in one scan) that look like two objects sharing a track_id; counted
# in the manifest (clusters.suspect) and warned about, kept unchanged.
SUSPECT_REASONS = ("mixed_labels", "spread")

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
FINITE_COLUMNS = ("z", "R", "detection_z", "detection_R", "sensor_pose", "target_state", "target_range", "dt", "ego_x",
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


def _first_failure(values: np.ndarray, ok: np.ndarray, rows=None):
    """``(row, value)`` of the first failing entry (``rows``: the entries' row numbers)."""
    i = int(np.flatnonzero(~ok)[0])
    return (int(i if rows is None else rows[i]), float(values[i]))


def check_inputs(dataset: RadarScenes, seq, name: str) -> tuple[np.ndarray, dict, list[str]]:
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


def suspect_clusters(seq, track_names, usable_tracked, starts, c_track, c_scene, px, py, name) -> tuple[dict, list[str]]:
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
