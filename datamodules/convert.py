"""RadarScenes layout -> Parquet windows of radar clusters, following the paper's protocol.

Per sequence (:mod:`datamodules.sequence_windows`; in parallel over sequences, one sequence in
memory per worker):

1. read and validate it (:mod:`datamodules.radarscenes`); NaN rows are counted; every
   value used is checked against its physical bounds
   (:mod:`datamodules.conversion_inputs`): an implausible detection, and every detection of a scan
   whose odometry is non-finite or implausible, is dropped and counted (``implausible``,
   ``bad_odometry``) with a warning naming the first; bad ground truth is an error;
2. keep detections labelled CAR, LARGE_VEHICLE, TRUCK or BUS that carry a track_id;
3. a cluster = one track in one scan (scene); sort by track, scan, compensated Doppler;
   clusters that look like two objects sharing a track_id (``conversion_inputs.SUSPECT_REASONS``) are
   counted and warned about, not changed;
4. per cluster: the b-point selection and the robust Doppler velocity fit with its
   covariance (:mod:`datamodules.selection`); the step's fused measurement (mean of the
   raw points, the fitted velocity) and its covariance: polar sensor noise, the contour
   offset, the rotation term; by default each of the b points carries b times it, so the
   b sequential updates count the step's information once (``point_covariance``); beside
   it, the selected raw points as radar detections (range, azimuth, compensated Doppler,
   the sensor's pose, their noise: ``detection_*`` columns);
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

import json
import multiprocessing
import os
import warnings
from dataclasses import replace
from pathlib import Path

import pyarrow.parquet as pq

from datamodules import files, layout, schema
from datamodules.layout import RadarNoise
from datamodules.radarscenes import RadarScenes, RadarScenesFormatError
from datamodules.conversion_inputs import SUSPECT_REASONS, ConvertOptions, sequence_splits
from datamodules.sequence_windows import DROP_REASONS, WINDOW_ID_STRIDE, convert_sequence
from datamodules.selection import MAX_POINTS

LOCK_NAME = ".convert.lock"  # in DST while a conversion runs (an OS lock: a killed run leaves none held)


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
