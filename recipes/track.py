"""``kalmanbench track``: the multi-target tracker over every scan of a RadarScenes-layout
dataset, tracks to Parquet with ids, scored against the ground truth where there is one.

Per sequence, scan by scan (a RadarScenes scene is one scan of one of the four radars):

1. the scan's moving detections (``|vr_compensated| >= --min-speed``; the static world and
   the stopped cars go) are clustered in the sequence frame (connected components of
   detections within ``--cluster-distance`` of each other): one cluster, one measurement;
2. each cluster becomes an ``(x, y, vx, vy)`` measurement like the converter's
   (``datamodules/sequence_windows.py``), without its point selection, Doppler spread and
   yaw-rate terms: the mean of every detection's position with their polar noise and the
   contour offset's variance, and the Doppler least-squares velocity with its covariance (an
   unobservable direction gets a large variance);
3. :class:`tracking.Tracker` steps with them (gate, GNN or JPDA, M-of-N confirmation,
   deletion after misses, births). A target is inside one radar's field of view and
   unseen by the others, so a track misses most scans: confirmation counts hits whenever
   they come (``confirm_window=None``) and deletion waits ``--max-misses`` scans. The
   defaults (4 m clusters, 5 hits, 30 and 2 misses) were chosen on the smoke simulation's
   training sequences, for the fewest tracks per object at the least GOSPA.

Written under ``OUT``: ``tracks/<sequence>.parquet`` (every track at every scan: the
sequence, the scan's timestamp and sensor, the track id, whether confirmed, the state and its
position covariance), ``summary.json`` (per sequence: scans, detections used, tracks, scans
per second; with ground truth, the mean GOSPA of the confirmed tracks against the objects
seen moving (a detection the tracker would use) in the last ``--visible-for`` seconds, and
the mean track-count error) and, with
``--figure``, ``tracks.png`` (one sequence's confirmed tracks over the true paths). Each file
is written under a temporary name and renamed when complete. The ground truth is read only
to score; nothing the tracker runs reads it.

Example:
    kalmanbench data simulate sim --preset smoke
    kalmanbench track sim tracked --filter imm --figure
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FILTERS = ("imm", "kf")
ASSOCIATIONS = ("most_pairs", "least_distance", "jpda")
TRACK_COLUMNS = ("sequence", "timestamp", "scan", "sensor_id", "track_id", "confirmed", "x", "y", "vx", "vy",
                 "var_x", "cov_xy", "var_y", "hits", "misses")


@dataclass(frozen=True)
class Scans:
    """A sequence's scans and their cluster measurements: ``time [S]`` (s from the first
    scan), ``timestamp [S]`` (µs), ``sensor_id [S]``, ``first [S]`` (each scan's first
    cluster), ``z [C, 4]``, ``R [C, 4, 4]``, and the moving detections that were used."""

    time: np.ndarray
    timestamp: np.ndarray
    sensor_id: np.ndarray
    first: np.ndarray
    z: np.ndarray
    R: np.ndarray
    detections: int

    def scan(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``(z, R)`` of scan ``index``."""
        end = self.first[index + 1] if index + 1 < len(self.first) else len(self.z)
        return self.z[self.first[index]:end], self.R[self.first[index]:end]


# What the command reads of a sequence, once: the clustering's fields and the scoring's.
READ_FIELDS = ("timestamp", "sensor_id", "range_sc", "azimuth_sc", "vr_compensated", "x_seq", "y_seq", "label_id",
               "track_id")


def cluster_scans(sequence, mountings: dict, min_speed: float, cluster_distance: float, noise=None) -> Scans:
    """The scans of a sequence (:meth:`~datamodules.radarscenes.RadarScenes.read_sequence`'s,
    with :data:`READ_FIELDS`), one ``(x, y, vx, vy)`` measurement per cluster of moving
    detections (module docstring); ``mountings``: the dataset's sensor mountings."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from datamodules import geometry
    from datamodules.conversion_inputs import ConvertOptions
    from datamodules.layout import RadarNoise
    from datamodules.selection import doppler_velocity

    noise = noise if noise is not None else RadarNoise()
    radar, scenes = sequence.radar, sequence.scenes
    moving = np.flatnonzero(np.abs(radar["vr_compensated"]) >= min_speed)
    scene = sequence.row_scene[moving]
    x, y = radar["x_seq"][moving], radar["y_seq"][moving]
    # Points of different scans lie 1e6 m apart on a third axis: one tree, no pair across scans.
    tree = cKDTree(np.stack([x, y, scene.astype(np.float64) * 1e6], -1))
    pairs = tree.query_pairs(cluster_distance, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(moving), len(moving)))
    _, label = connected_components(graph, directed=False)
    order = np.lexsort((label, scene))  # clusters contiguous, in scan order
    moving, scene, label, x, y = moving[order], scene[order], label[order], x[order], y[order]
    starts = np.flatnonzero(np.r_[True, label[1:] != label[:-1]]) if len(moving) else np.zeros(0, np.int64)
    counts = np.diff(np.r_[starts, len(moving)])
    mounts = np.array([mountings[k] for k in sorted(mountings)])
    odometry = sequence.odometry
    ego_yaw = odometry["yaw_seq"][scenes.odometry_index[scene]]
    azimuth = radar["azimuth_sc"][moving]
    angle = azimuth + mounts[radar["sensor_id"][moving].astype(np.int64) - 1, 2] + ego_yaw
    azimuth_std = noise.azimuth_std(azimuth)
    var_xx, var_xy, var_yy = geometry.polar_position_covariance(radar["range_sc"][moving], angle, noise.range_std, azimuth_std)
    n = len(starts)
    z, R = np.zeros((n, 4)), np.zeros((n, 4, 4))
    if n:
        fit = doppler_velocity(angle, radar["vr_compensated"][moving], starts, counts, noise.doppler_std,
                               noise.unobserved_velocity_std, observable_std=noise.observable_velocity_std,
                               angle_variance=azimuth_std**2)
        z[:, 0], z[:, 1] = np.add.reduceat(x, starts) / counts, np.add.reduceat(y, starts) / counts
        z[:, 2:] = fit.velocity
        square = (counts * counts).astype(np.float64)
        offset = ConvertOptions().offset_variance  # the visible contour lies off the centre, common to the cluster
        R[:, 0, 0] = np.add.reduceat(var_xx, starts) / square + offset
        R[:, 1, 1] = np.add.reduceat(var_yy, starts) / square + offset
        R[:, 0, 1] = R[:, 1, 0] = np.add.reduceat(var_xy, starts) / square
        R[:, 2:, 2:] = fit.covariance
    cluster_scan = scene[starts] if n else np.zeros(0, np.int64)
    first = np.searchsorted(cluster_scan, np.arange(len(scenes)))
    timestamp = scenes.timestamp.astype(np.int64)
    return Scans(time=(timestamp - timestamp[0]) * 1e-6 if len(timestamp) else np.zeros(0), timestamp=timestamp,
                 sensor_id=scenes.sensor_id.astype(np.int64), first=first, z=z, R=R, detections=len(moving))


def make_tracker(filter_name: str, association: str, max_misses: int = 30, confirm_hits: int = 5,
                 tentative_misses: int = 2):
    """The tracker of ``kalmanbench track``: the project's untuned IMM (or CA Kalman filter) in
    float64 on ``(x, y, vx, vy)`` clusters."""
    from estimators import IMM, KalmanFilter
    from tracking import Tracker

    estimator = (IMM() if filter_name == "imm" else KalmanFilter()).double()
    probabilistic = {}
    if association == "jpda":
        # Ghost detections over a 200 m x 200 m area with velocities of ~5 m/s per axis, about one a scan.
        probabilistic = dict(detection_probability=0.9, clutter_density=1.0 / (200.0**2 * 2 * math.pi * 5.0**2))
    return Tracker(estimator, confirm_hits=confirm_hits, confirm_window=None, tentative_misses=tentative_misses,
                   max_misses=max_misses, association=association, **probabilistic)


def track_sequence(tracker, scans: Scans, name: str, progress=None) -> dict[str, np.ndarray]:
    """Run ``tracker`` over ``scans``: every track at every scan, as :data:`TRACK_COLUMNS`."""
    import torch

    from estimators import keys

    rows: dict[str, list] = {k: [] for k in TRACK_COLUMNS}
    tracks = None
    for index in range(len(scans.time)):
        z, R = scans.scan(index)
        tracks = tracker.step(tracks, float(scans.time[index]), torch.from_numpy(z), torch.from_numpy(R))
        n = len(tracks)
        state = tracks.state[keys.POSTERIOR_STATE].numpy()
        covariance = tracks.state[keys.POSTERIOR_COVARIANCE].numpy()
        for column, values in (("sequence", [name] * n), ("timestamp", np.full(n, scans.timestamp[index])),
                               ("scan", np.full(n, index)), ("sensor_id", np.full(n, scans.sensor_id[index])),
                               ("track_id", tracks.ids.numpy()), ("confirmed", tracks.confirmed.numpy()),
                               ("x", state[:, 0]), ("y", state[:, 1]), ("vx", state[:, 2]), ("vy", state[:, 3]),
                               ("var_x", covariance[:, 0, 0]), ("cov_xy", covariance[:, 0, 1]),
                               ("var_y", covariance[:, 1, 1]), ("hits", tracks.updates.numpy()),
                               ("misses", tracks.misses.numpy())):
            rows[column].append(np.asarray(values))
        if progress is not None:
            progress.update(1)
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}


def visible_truth(sequence, ground_truth_path, timestamps: np.ndarray, visible_for: float, min_speed: float):
    """At each of ``timestamps`` (µs), the true ``(x, y)`` of every object with a detection the
    tracker would use (any sensor, any label but static, ``|vr_compensated| >= min_speed``) in
    the last ``visible_for`` seconds; None without ground truth (``ground_truth_path`` None)."""
    if ground_truth_path is None:
        return None
    from datamodules.layout import Label
    from datamodules.sequence_windows import _ground_truth, _interpolate_truth

    radar = sequence.radar
    objects = ((radar["track_id"] != b"") & (radar["label_id"] != int(Label.STATIC))
               & (np.abs(radar["vr_compensated"]) >= min_speed))
    seen_time = radar["timestamp"][objects].astype(np.int64)
    order = np.argsort(seen_time, kind="stable")
    names, seen_code = np.unique(radar["track_id"][objects], return_inverse=True)
    seen_time, seen_code = seen_time[order], seen_code[order]
    code, columns = _ground_truth(ground_truth_path, names)  # the converter's reader: checked, sorted by (object, time)
    window = int(visible_for * 1e6)
    low = np.searchsorted(seen_time, timestamps - window, side="right")  # detections in (stamp - window, stamp]
    high = np.searchsorted(seen_time, timestamps, side="right")
    truth = []
    for stamp, start, end in zip(timestamps, low, high):
        recent = np.unique(seen_code[start:end])
        state, _, found = _interpolate_truth(code, columns, recent, np.full(len(recent), stamp, np.int64))
        truth.append(state[found, :2])
    return truth


def score(rows: dict[str, np.ndarray], truth: list[np.ndarray], cutoff: float) -> dict:
    """Mean GOSPA (``c = cutoff``, ``p = 2``) of the confirmed tracks and mean absolute
    track-count error, over the scans."""
    import torch

    from tracking import gospa

    values, count_errors = [], []
    confirmed = rows["confirmed"].astype(bool)
    for index, objects in enumerate(truth):
        mine = confirmed & (rows["scan"] == index)
        estimates = np.stack([rows["x"][mine], rows["y"][mine]], -1)
        values.append(gospa(torch.from_numpy(objects), torch.from_numpy(estimates), c=cutoff)["gospa"])
        count_errors.append(abs(int(mine.sum()) - len(objects)))
    return {"gospa_mean": float(np.mean(values)) if values else None, "gospa_cutoff_m": cutoff,
            "track_count_error_mean": float(np.mean(count_errors)) if count_errors else None,
            "objects_per_scan_mean": float(np.mean([len(t) for t in truth])) if truth else None}


def write_tracks(path: Path, rows: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from datamodules import files

    table = pa.table({k: pa.array(rows[k], type=pa.string() if k == "sequence" else None) for k in TRACK_COLUMNS})
    files.write_atomically(path, lambda temporary: pq.write_table(table, temporary))


def write_figure(path: Path, name: str, rows: dict[str, np.ndarray], truth: list[np.ndarray] | None) -> None:
    """The confirmed tracks of one sequence (a colour per id) over the true positions (grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from datamodules import files

    figure, axes = plt.subplots(figsize=(8, 8))
    if truth:
        every = np.concatenate([t for t in truth if len(t)]) if any(len(t) for t in truth) else np.zeros((0, 2))
        axes.scatter(every[:, 0], every[:, 1], s=2, c="0.75", label="true positions (seen objects)")
    confirmed = rows["confirmed"].astype(bool)
    for track_id in np.unique(rows["track_id"][confirmed]):
        mine = confirmed & (rows["track_id"] == track_id)
        axes.plot(rows["x"][mine], rows["y"][mine], lw=1.2)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m, sequence frame)")
    axes.set_ylabel("y (m, sequence frame)")
    axes.set_title(f"{name}: {len(np.unique(rows['track_id'][confirmed]))} confirmed tracks")
    if truth:
        axes.legend(loc="best")
    try:
        files.write_atomically(path, lambda temporary: figure.savefig(temporary, dpi=120, format="png"))
    finally:
        plt.close(figure)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kalmanbench track", description=__doc__.splitlines()[0])
    parser.add_argument("src", help="RadarScenes root (folder with sequences.json, or its parent)")
    parser.add_argument("out", help="output folder (tracks/<sequence>.parquet, summary.json, tracks.png)")
    parser.add_argument("--sequences", nargs="+", default=None, help="which sequences (default: every sequence of --categories)")
    parser.add_argument("--categories", nargs="+", default=None,
                        help="the sequences of these categories, e.g. test eight follow (default: all)")
    parser.add_argument("--filter", choices=FILTERS, default="imm", help="the tracks' filter (default: %(default)s)")
    parser.add_argument("--association", choices=ASSOCIATIONS, default="most_pairs",
                        help="GNN (most_pairs, least_distance) or JPDA (default: %(default)s)")
    parser.add_argument("--min-speed", type=float, default=0.5,
                        help="least |compensated Doppler| of a detection that is tracked, m/s (default: %(default)s)")
    parser.add_argument("--cluster-distance", type=float, default=4.0,
                        help="detections of one scan this close (m) are one object (default: %(default)s)")
    parser.add_argument("--confirm-hits", type=int, default=5, help="hits that confirm a track (default: %(default)s)")
    parser.add_argument("--max-misses", type=int, default=30,
                        help="consecutive scans without a hit that delete a confirmed track; a scan is one of the "
                             "four radars', most of which do not see the object (default: %(default)s)")
    parser.add_argument("--tentative-misses", type=int, default=2,
                        help="consecutive scans without a hit that delete a tentative track (default: %(default)s)")
    parser.add_argument("--visible-for", type=float, default=0.5,
                        help="with ground truth: an object detected moving within this many seconds is one to track "
                             "(default: %(default)s)")
    parser.add_argument("--cutoff", type=float, default=5.0, help="GOSPA's cut-off c, m (default: %(default)s)")
    parser.add_argument("--figure", action="store_true", help="also draw the first sequence's tracks over the truth")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _checked(args) -> None:
    for name in ("min_speed", "cluster_distance", "visible_for", "cutoff"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > (0 if name != "min_speed" else -1e-300)):
            raise ValueError(f"--{name.replace('_', '-')}: expected a positive number, got {value!r}")
    for name in ("confirm_hits", "max_misses", "tentative_misses"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(args, name)}")


def run(args) -> dict:
    from tqdm.auto import tqdm

    from datamodules import files
    from datamodules.radarscenes import RadarScenes

    _checked(args)
    dataset = RadarScenes(args.src)
    from datamodules.layout import SEQUENCE_CATEGORIES

    unknown = sorted(set(args.categories or ()) - set(SEQUENCE_CATEGORIES))
    if unknown:
        raise ValueError(f"--categories: {unknown} are not categories; expected some of {list(SEQUENCE_CATEGORIES)}")
    names = dataset.sequence_names(args.categories)
    if args.sequences is not None:
        missing = sorted(set(args.sequences) - set(names))
        if missing:
            raise KeyError(f"{args.src}: no sequences {missing} (it has {names[:5]}{' ...' if len(names) > 5 else ''})")
        names = [n for n in names if n in set(args.sequences)]
    out = files.make_output_dir(Path(args.out))
    (out / "tracks").mkdir(exist_ok=True)
    tracker = make_tracker(args.filter, args.association, args.max_misses, args.confirm_hits, args.tentative_misses)
    prepared = []
    for name in names:  # each sequence read once, for its clusters and its truth
        sequence = dataset.read_sequence(name, fields=READ_FIELDS)
        scans = cluster_scans(sequence, dataset.mountings, args.min_speed, args.cluster_distance)
        truth = visible_truth(sequence, dataset.ground_truth_path(name), scans.timestamp, args.visible_for, args.min_speed)
        prepared.append((name, scans, truth))
    summary = {"settings": {k: v for k, v in vars(args).items() if k not in ("src", "out", "no_progress")},
               "sequences": {}}
    with tqdm(total=sum(len(s.time) for _, s, _ in prepared), desc="tracking", unit="scan", disable=args.no_progress) as bar:
        for index, (name, scans, truth) in enumerate(prepared):
            started = time.perf_counter()
            rows = track_sequence(tracker, scans, name, bar)
            elapsed = time.perf_counter() - started
            write_tracks(out / "tracks" / f"{name}.parquet", rows)
            entry = {"category": dataset.sequences[name],
                     "scans": int(len(scans.time)), "moving_detections": scans.detections, "clusters": int(len(scans.z)),
                     "tracks": int(len(np.unique(rows["track_id"]))),
                     "confirmed_tracks": int(len(np.unique(rows["track_id"][rows["confirmed"].astype(bool)]))),
                     "scans_per_s": len(scans.time) / elapsed if elapsed > 0 else None}
            if truth is not None:
                entry.update(score(rows, truth, args.cutoff))
            summary["sequences"][name] = entry
            if args.figure and index == 0:
                write_figure(out / "tracks.png", name, rows, truth)
    files.write_atomically(out / "summary.json", lambda temporary: temporary.write_text(json.dumps(summary, indent=1)))
    return summary


def main(argv: list[str]) -> int:
    from datamodules.radarscenes import RadarScenesFormatError

    args = _parser().parse_args(argv)
    started = time.perf_counter()
    try:
        import scipy  # noqa: F401  (the gate's chi-square quantile, the assignment, the clustering)
    except ImportError:
        print("kalmanbench track: error: the tracker needs scipy; install kalmanbench[tracking]", file=sys.stderr)
        return 1
    try:
        summary = run(args)
    except (RadarScenesFormatError, OSError, KeyError, ValueError) as err:  # the user's to fix
        if os.environ.get("KALMANBENCH_DEBUG"):
            raise
        print(f"kalmanbench track: error: {err}", file=sys.stderr)
        return 1
    for name, entry in summary["sequences"].items():
        scored = f", GOSPA {entry['gospa_mean']:.2f} m" if entry.get("gospa_mean") is not None else ""
        print(f"{name}: {entry['scans']} scans, {entry['confirmed_tracks']} confirmed tracks{scored}")
    print(f"tracked {len(summary['sequences'])} sequences into {args.out} in {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
