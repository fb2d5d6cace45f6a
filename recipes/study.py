"""The study, end to end: data -> KalmanNet and a tuned IMM trained -> every estimator evaluated -> report.

Reproduces the evaluation protocol of Mehrfard et al. (2024), "Performance Evaluation of Deep
Learning-Based State Estimation: A Comparative Study of KalmanNet": KalmanNet trained on radar
clusters against centroid targets (what real RadarScenes allows), compared with an untuned IMM
on an ``eight`` and a ``follow`` drive, each one continuous track, by RMSE, MAE, σ, NEES, NIS
and covariance volume; plus the rows the paper lacked: the measurement itself (the baseline every
filter must beat), a CA Kalman filter, an IMM tuned by gradient descent through the same trainer
(against the true centre), an oracle told the true acceleration, and KalmanNet trained against
the true centre; and the IMM (EKF modes) and a CA EKF on the raw radar detections (range,
azimuth, compensated Doppler), without the Cartesian pre-fit, on the same windows. A
calibration control runs the filters on the same windows with the measurements replaced by
truth plus noise drawn from the written R: a correctly specified filter is consistent there, so
what remains on the real measurements is what R does not describe.

Protocol: three splits by sequence: ``train`` (trained on), ``validation`` (early stopping and
every other choice) and ``test``, held out: nothing trains or selects on it, and the report's
held-out numbers are its (beside the two drives). The simulator writes test sequences of its
own; a real RadarScenes copy (train and validation only) has every other validation sequence
in natural name order converted into ``test`` (``datamodules.conversion_inputs.sequence_splits``). The
test split and the drives keep their short tracks and tails (padded windows, whose padded
steps no metric counts). The study runs ``--seeds N`` seeds, each with its own simulated world
(data seed ``s``) and its own initialisation and training seed (``1000 + s``); every number it
reports is the mean over seeds with its range, and a conclusion against the paper is drawn only
where every seed draws it.

    kalmanbench study --preset default --out study           # synthetic data, 3 seeds
    kalmanbench study --data /path/to/RadarScenes --out real  # a real RadarScenes copy
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path

import lightning as L
import torch

from datamodules.cluster_files import read_manifest
from datamodules.clusters import RadarClusterDataModule
from estimators import IMM
from recipes.evaluation import EvaluationSet, calibration_batch, combine_seeds, evaluate_sets, mean_over_seeds, rounded
from recipes.motion_fit import QUANTILES, candidate_turn_rates, learned_turn_rates, with_turn_rate
from recipes.noise_fit import position_noise_scale, scale_position_noise
from recipes.protocol import (CALIBRATED, CALIBRATION, CONTINUOUS, EVALUATION_WINDOWS, HELD_OUT, HELD_OUT_CENTROID,
                              INIT_SEED_OFFSET, PADDED_SPLITS, PRESETS, SCENES, SELECTION, SELECTION_CENTROID, Row,
                              StudyPreset, VISIBLE_FACE_ROW, VISIBLE_FACE_ROWS, estimators)
from recipes.r_test import aspect_table, nees_by_aspect
from recipes.task import EstimatorTask, class_name


def _say(message: str) -> None:
    print(f"[study {time.strftime('%H:%M:%S')}] {message}", flush=True)


class Stopwatch:
    """Wall time of each stage, in the order they ran: in all (``seconds``) and per seed
    (``per_seed[stage][i]``, the i-th seed's; set :attr:`seed_index` before a seed's stages)."""

    def __init__(self, n_seeds: int = 1) -> None:
        self.seconds: dict[str, float] = {}
        self.per_seed: dict[str, list[float]] = {}
        self.n_seeds, self.seed_index = n_seeds, 0

    def __call__(self, stage: str, work: Callable):
        start = time.perf_counter()
        result = work()
        elapsed = time.perf_counter() - start
        self.seconds[stage] = self.seconds.get(stage, 0.0) + elapsed
        self.per_seed.setdefault(stage, [0.0] * self.n_seeds)[self.seed_index] += elapsed
        return result


def conversion_parameters(manifest: dict) -> dict:
    """The manifest's conversion parameters with the noise's source file named, not located,
    so the same data converted in another folder gives the same parameters."""
    parameters = dict(manifest.get("parameters", {}))
    if "noise_source" in parameters:
        parameters["noise_source"] = Path(str(parameters["noise_source"])).name
    return parameters


def manifest_hash(manifest: dict) -> str:
    """sha256 of the data manifest's content with its file paths left out, so the same data
    converted into another folder hashes the same."""
    content = {k: v for k, v in manifest.items() if k not in ("source", "mounting_source")}
    content["parameters"] = conversion_parameters(manifest)
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _versions() -> dict[str, str]:
    import lightning
    import numpy
    import pyarrow
    import tensordict
    import torchrl

    return {"python": platform.python_version(), "torch": torch.__version__, "tensordict": tensordict.__version__,
            "torchrl": torchrl.__version__, "lightning": lightning.__version__, "numpy": numpy.__version__,
            "pyarrow": pyarrow.__version__}


def prepare_data(out: Path, preset: StudyPreset, seed: int, data: str | None, clock: Stopwatch) -> dict[str, Path]:
    """Simulate (or take ``data``, a RadarScenes root) and convert, once per kind of target.

    Returns ``{"centroid": ..., "ground_truth": ...}``: train, validation and test against the
    cluster centroid (the reproduction: what real data allows) and against the object's
    centre (only simulated data have it; a real source gives its centroids in both). The test
    split and the drives are converted with their short tails padded (:data:`PADDED_SPLITS`);
    a source without test sequences (real RadarScenes) has every other validation sequence
    converted into the test split (``datamodules.conversion_inputs.sequence_splits``).
    """
    from datamodules.convert import convert_dataset
    from datamodules.radarscenes import RadarScenes
    from datamodules.simulate import simulate_dataset

    if data is None:
        raw = out / "raw"
        _say(f"simulating the '{preset.simulation}' corpus (seed {seed}) into {raw} (kept if it is there already)")
        try:  # reuses a finished simulation of the same preset and seed, refuses any other
            clock("simulate", lambda: simulate_dataset(raw, preset=preset.simulation, seed=seed))
        except FileExistsError as err:
            raise FileExistsError(f"{err}; this study asks for preset {preset.simulation!r}, seed {seed}: "
                                  "use another --out, or that preset and seed") from None
        split_validation = False
    else:
        raw = Path(data)
        split_validation = "test" not in set(RadarScenes(raw).sequences.values())
        if split_validation:
            _say(f"{raw} has no test sequences: every other validation sequence (natural name order: the 2nd, 4th, ...) "
                 "is converted into the held-out test split")
    converted = {}
    # A real source has no ground truth: its one conversion serves as both.
    for targets in ("centroid", "ground_truth") if data is None else ("centroid",):
        path = out / ("clusters" if targets == "ground_truth" else "clusters_centroid")
        _say(f"converting {raw} to radar-cluster windows (K = {preset.window}, {targets} targets; {', '.join(PADDED_SPLITS)} "
             f"with their tails of >= {preset.min_tail} steps padded) in {path}")
        clock(f"convert ({targets})", lambda: convert_dataset(
            raw, path, window=preset.window, targets=targets, workers=min(2, os.cpu_count() or 1), tail="drop",
            min_tail=preset.min_tail, pad_splits=PADDED_SPLITS, test_from_validation=split_validation))
        converted[targets] = path
    converted.setdefault("ground_truth", converted["centroid"])
    return converted


def clusters_kept(manifest: dict) -> dict[str, float | None]:
    """Per split, the fraction of its vehicle clusters (one track in one scan) that are steps
    of a converted window (the rest: tracks and tails too short for a window)."""
    return {split: (entry["clusters_in_windows"] / entry["clusters"] if entry.get("clusters") else None)
            for split, entry in manifest["splits"].items()}


def _trainer(out: Path, name: str, epochs: int, patience: int, progress: bool) -> tuple[L.Trainer, L.pytorch.callbacks.ModelCheckpoint]:
    slug = name.replace(" ", "_").replace("(", "").replace(")", "")
    best = L.pytorch.callbacks.ModelCheckpoint(dirpath=out / "checkpoints" / slug, filename="best", monitor="val/loss",
                                               mode="min", save_top_k=1, save_weights_only=True, enable_version_counter=False)
    stop = L.pytorch.callbacks.EarlyStopping(monitor="val/loss", mode="min", patience=patience)
    trainer = L.Trainer(
        max_epochs=epochs, accelerator="auto", devices=1, callbacks=[best, stop],
        plugins=[EstimatorTask.CHECKPOINT_IO()],  # checkpoints whole or absent (recipes/checkpoints.py)
        logger=L.pytorch.loggers.CSVLogger(out / "logs", name=slug), enable_progress_bar=progress,
        enable_model_summary=False, log_every_n_steps=1, num_sanity_val_steps=0, deterministic=True)
    return trainer, best


def train(out: Path, name: str, task: EstimatorTask, datamodule: RadarClusterDataModule, epochs: int, patience: int,
          progress: bool) -> dict:
    """Fit ``task`` until its validation loss stops improving; keep the best epoch's weights."""
    trainer, best = _trainer(out, name, epochs, patience, progress)
    trainer.fit(task, datamodule=datamodule)
    score = best.best_model_score
    if not best.best_model_path or score is None or not math.isfinite(float(score)):  # Lightning keeps a NaN epoch as inf
        raise ValueError(f"the study's {name} ({class_name(task.estimator)}) recorded no best checkpoint: its validation "
                         f"loss was never finite in {trainer.current_epoch} epochs ({task.skipped_steps} of "
                         f"{trainer.global_step + task.skipped_steps} optimiser steps skipped for a non-finite loss or "
                         f"gradient); its logs are in {out / 'logs'}")
    checkpoint = torch.load(best.best_model_path, map_location="cpu", weights_only=True)
    task.load_state_dict(checkpoint["state_dict"])
    torch.save(task.estimator.state_dict(), Path(best.best_model_path).with_name("estimator.pt"))
    return {"epochs_run": trainer.current_epoch, "best_epoch": int(checkpoint["epoch"]),
            "best_validation_loss": float(best.best_model_score), "steps": trainer.global_step,
            "skipped_steps": task.skipped_steps, "max_epochs": epochs, "patience": patience}


def _count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: {value!r}, expected an integer >= {minimum}")
    return value


class SeedData:
    """One seed's data: its converted folders, its manifest, its data modules and its
    evaluation sets."""

    def __init__(self, index: int, data_seed: int, init_seed: int, folder: Path, converted: dict[str, Path],
                 precision: str) -> None:
        self.index, self.data_seed, self.init_seed, self.folder = index, data_seed, init_seed, folder
        self.converted, self.precision = converted, precision
        self.manifest = read_manifest(str(converted["ground_truth"]))
        self.simulated = self.manifest["targets"]["ground_truth"] > 0
        splits = self.manifest["splits"]
        if splits.get(HELD_OUT, {}).get("windows", 0) == 0:
            raise ValueError(f"{converted['ground_truth']}: no windows in the held-out split {HELD_OUT!r} (windows per "
                             f"split: { {s: v['windows'] for s, v in splits.items()} }); the study concludes nothing "
                             "without a split that nothing trains or selects on")
        self.scenes = [s for s in SCENES if splits.get(s, {}).get("windows", 0) > 0]
        self.made: dict[tuple, RadarClusterDataModule] = {}
        self.noise_scales: dict[str, float] = {}  # a fit_position_noise row's factor, by row
        self.turn_rates: dict[str, dict] = {}  # a fit_turn_rate row's candidates, their validation RMSE and the choice

    def datamodule(self, targets: str, batch_size: int, measurement: str = "cartesian") -> RadarClusterDataModule:
        """One checked data module per (targets, batch size, measurement form), shared by training and evaluation."""
        key = (targets, batch_size, measurement)
        if key not in self.made:
            self.made[key] = RadarClusterDataModule(
                str(self.converted[targets]), batch_size=batch_size, seed=self.init_seed, generate=False,
                test_splits=[HELD_OUT, SELECTION, *self.scenes], pin_memory=False, precision=self.precision,
                measurement=measurement)
            self.made[key].setup("test")
        return self.made[key]

    def fitted_noise(self, row: Row, name: str):
        """For a row with ``fit_position_noise``: the batch transform that rescales R's position
        block by the factor fitted on this seed's training split (true centre), else None."""
        if not row.fit_position_noise:
            return None
        if name not in self.noise_scales:
            train = self.datamodule("ground_truth", EVALUATION_WINDOWS["cartesian"])._loader("train", train=False)
            self.noise_scales[name] = position_noise_scale(train, row.estimator.measurement)
            _say(f"seed {self.data_seed}: {name}'s position noise, fitted on the training split: "
                 f"{self.noise_scales[name]:.3g} x the converter's R")
        scale = self.noise_scales[name]
        return lambda batch: scale_position_noise(batch, scale)

    def fitted_turn_rate(self, row: Row, name: str, estimator: IMM, dtype: torch.dtype) -> IMM:
        """``estimator`` with its turn modes at the candidate (quantiles of this seed's training
        split's yaw rates) whose position RMSE on the validation split is the lowest."""
        train = self.datamodule("ground_truth", EVALUATION_WINDOWS["cartesian"])._loader("train", train=False)
        candidates = candidate_turn_rates(train)
        truth = self.datamodule("ground_truth", EVALUATION_WINDOWS[row.measurement], row.measurement)
        transform = self.fitted_noise(row, name) or (lambda batch: batch)
        validation = EvaluationSet(lambda: map(transform, truth._loader(SELECTION, train=False)))
        scores = {}
        for rate in dict.fromkeys(candidates):
            (values, _), = evaluate_sets(with_turn_rate(estimator, rate).eval(), [(SELECTION, validation)],
                                         row.measurement, dtype).values()
            scores[rate] = values["position_rmse"]
        chosen = min(scores, key=scores.get)
        self.turn_rates[name] = {"quantiles": list(QUANTILES), "candidates": candidates,
                                 "validation_position_rmse": [scores[c] for c in candidates], "chosen": chosen}
        _say(f"seed {self.data_seed}: {name}'s turn rate, chosen on the validation split among the training split's "
             f"yaw-rate quantiles {candidates} rad/s: {chosen} rad/s")
        return with_turn_rate(estimator, chosen)

    def sets(self, measurement: str, row: Row, name: str) -> dict[str, EvaluationSet]:
        """The evaluation sets of estimator ``name`` (``row``), in report order, with the
        measurement in its form."""
        batch_size = EVALUATION_WINDOWS[measurement]
        centroid, truth = (self.datamodule(t, batch_size, measurement) for t in ("centroid", "ground_truth"))
        sets = {
            HELD_OUT_CENTROID: EvaluationSet(lambda: centroid._loader(HELD_OUT, train=False)),
            **({HELD_OUT: EvaluationSet(lambda: truth._loader(HELD_OUT, train=False))} if self.simulated else {}),
            **{scene: EvaluationSet(lambda s=scene: truth._loader(s, train=False)) for scene in self.scenes},
            **{CONTINUOUS[scene]: EvaluationSet(continuous=(str(self.converted["ground_truth"]), scene))
               for scene in self.scenes},
            SELECTION_CENTROID: EvaluationSet(lambda: centroid._loader(SELECTION, train=False)),
            **({SELECTION: EvaluationSet(lambda: truth._loader(SELECTION, train=False))} if self.simulated else {}),
        }
        transform = self.fitted_noise(row, name)
        if transform is not None:  # every batch with the noise fitted on the training split
            sets = {split: EvaluationSet(windows=None if s.windows is None else (lambda w=s.windows: map(transform, w())),
                                         continuous=s.continuous, transform=transform) for split, s in sets.items()}
        if self.simulated and name in CALIBRATED:
            model = getattr(row.estimator, "measurement", None)  # the row's own: h(truth) + noise from its R
            scaled = transform if transform is not None else (lambda b: b)

            def calibration():  # the noise drawn from the R the row is given
                generator = torch.Generator().manual_seed(self.data_seed)
                return (calibration_batch(scaled(b), generator, model) for b in truth._loader(HELD_OUT, train=False))
            sets[CALIBRATION] = EvaluationSet(calibration)
        if row.needs_truth:  # its targets must hold the true acceleration
            sets = {split: s for split, s in sets.items() if not split.endswith("_centroid")}
        return sets


def run_study(preset: str = "default", out: str | Path = "study", seed: int = 0, data: str | None = None,
              progress: bool = True, precision: str = "float32", seeds: int | None = None,
              threads: int | None = 1) -> dict:
    """Run the whole study; writes ``out/report.md``, ``out/metrics.json``, ``out/figures/``.

    ``seeds`` seeds are run (default: the preset's), the i-th with data seed ``seed + i`` (its
    own simulated world, in ``out/seed_<data seed>/``, and its calibration noise) and
    initialisation and training seed ``1000 + seed + i`` (KalmanNet's weights, the data
    order). A real source (``data``) is converted once, into ``out/``; its seeds differ in
    their initialisation and training only. The rows that are not trained are the same
    estimator on every seed: each is evaluated once, over every seed's sets together
    (:func:`evaluate_sets`). metrics.json's ``results[estimator][split][metric]`` is the mean
    over seeds, ``<metric>_per_seed`` beside it each seed's value. ``precision`` is the dtype
    every estimator computes in (``float32`` or ``float64``); ``threads`` torch's intra-op
    threads while the study runs (None: leave torch's setting).
    Returns the metrics.json content.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: {preset!r}, expected one of {sorted(PRESETS)}")
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision: {precision!r}, expected 'float32' or 'float64'")
    _count("seed", seed, 0)
    n_seeds = PRESETS[preset].seeds if seeds is None else _count("seeds", seeds, 1)
    if threads is not None:
        _count("threads", threads, 1)
    before = torch.get_num_threads()
    try:
        if threads is not None:
            torch.set_num_threads(threads)
        return _run_study(preset, Path(out), seed, n_seeds, data, progress, precision)
    finally:
        torch.set_num_threads(before)


def _run_study(preset: str, out: Path, seed: int, n_seeds: int, data: str | None, progress: bool, precision: str) -> dict:
    from recipes.report import write_atomically, write_report

    config, dtype = PRESETS[preset], getattr(torch, precision)
    data_seeds = [seed + i for i in range(n_seeds)]
    init_seeds = [INIT_SEED_OFFSET + s for s in data_seeds]
    out.mkdir(parents=True, exist_ok=True)
    clock, started = Stopwatch(n_seeds), time.perf_counter()
    worlds, converted = [], None
    for index, (data_seed, init_seed) in enumerate(zip(data_seeds, init_seeds)):
        clock.seed_index = index
        _say(f"seed {index + 1} of {n_seeds}: data seed {data_seed}, initialisation and training seed {init_seed}")
        folder = out / f"seed_{data_seed}" if data is None else out
        if data is None or converted is None:  # a real source is the same data for every seed
            converted = prepare_data(folder, config, data_seed, data, clock)
        worlds.append(SeedData(index, data_seed, init_seed, folder, converted, precision))
    simulated = worlds[0].simulated
    rows = [estimators(world.init_seed) for world in worlds]
    results = [{} for _ in worlds]
    traces, trained, described, aspect_nees = {}, {}, {}, {}

    def locate_nees(name: str, world: SeedData, estimator, sets: dict, key) -> None:
        """For a visible-face row on simulated data: where its held-out NEES comes from, per aspect."""
        if name in VISIBLE_FACE_ROWS and world.simulated:
            aspect_nees.setdefault(name, [None] * len(worlds))[world.index] = clock(
                f"NEES by aspect of {name}", lambda: nees_by_aspect(estimator, sets[key].windows()))
    for name, row in rows[0].items():
        if (row.needs_truth or row.trained_on == "ground_truth" or row.fit_position_noise or row.fit_turn_rate) and not simulated:
            _say(f"no ground truth in this data: the {name!r} row is left out")
            continue
        described[name] = repr(row.estimator.double() if precision == "float64" else row.estimator)
        if row.trained_on is None and not (row.fit_position_noise or row.fit_turn_rate):
            # The same estimator on every seed: rolled out once over every seed's sets.
            estimator = (row.estimator.double() if precision == "float64" else row.estimator).eval()
            clock.seed_index = 0
            _say(f"evaluating {name} on the {n_seeds} seed(s) at once")
            sets = [((world.index, split), s) for world in worlds for split, s in world.sets(row.measurement, row, name).items()]
            keep = [(0, split) for split in CONTINUOUS.values()]
            for (index, split), (values, trace) in clock(f"evaluate {name}", lambda: evaluate_sets(
                    estimator, sets, row.measurement, dtype, keep, EVALUATION_WINDOWS[row.measurement])).items():
                results[index].setdefault(name, {})[split] = values
                if trace is not None:
                    traces.setdefault(name, {})[split] = trace
            for world in worlds:
                clock.seed_index = world.index
                locate_nees(name, world, estimator, dict(sets), (world.index, HELD_OUT))
            continue
        for world, seed_rows in zip(worlds, rows):
            clock.seed_index = world.index
            estimator = seed_rows[name].estimator
            estimator = estimator.double() if precision == "float64" else estimator
            if row.trained_on is not None:
                imm = isinstance(estimator, IMM)
                dm = world.datamodule(row.trained_on, config.imm_batch_size if imm else config.batch_size)
                # KalmanNet's learning rate ramps up over its first epoch (EstimatorTask.warmup_steps): at the full
                # rate from the first step, one initialisation in ten of the default data diverged.
                first_epoch = -(-world.manifest["splits"]["train"]["windows"] // config.batch_size)
                task = EstimatorTask(estimator, learning_rate=config.imm_learning_rate if imm else config.learning_rate,
                                     precision=precision, warmup_steps=0 if imm else first_epoch,
                                     parameter_learning_rates={"omega": config.imm_turn_rate_learning_rate} if imm else None)
                epochs = config.imm_epochs if imm else config.kalmannet_epochs
                _say(f"seed {world.data_seed}: training {name} against {row.trained_on} targets: up to {epochs} epoch(s) on "
                     f"{world.manifest['splits']['train']['windows']} training windows, early stopping on the validation loss")
                L.seed_everything(world.init_seed, workers=True, verbose=False)
                info = clock(f"train {name}", lambda: train(world.folder, name, task, dm, epochs, config.patience, progress))
                trained.setdefault(name, {"targets": row.trained_on, "max_epochs": epochs, "patience": config.patience,
                                          "seeds": []})
                trained[name]["seeds"].append({"data_seed": world.data_seed, "init_seed": world.init_seed,
                                               **{k: v for k, v in info.items() if k not in ("max_epochs", "patience")},
                                               "warmup_steps": task.warmup_steps,
                                               **({"turn_rates": learned_turn_rates(task.estimator)} if imm else {})})
                estimator = task.estimator
            if row.fit_turn_rate:
                estimator = clock(f"fit {name}'s turn rate", lambda: world.fitted_turn_rate(row, name, estimator, dtype))
            estimator = estimator.eval()
            _say(f"seed {world.data_seed}: evaluating {name}")
            sets = list(world.sets(row.measurement, row, name).items())
            keep = list(CONTINUOUS.values()) if world.index == 0 else []
            for split, (values, trace) in clock(f"evaluate {name}", lambda: evaluate_sets(
                    estimator, sets, row.measurement, dtype, keep, EVALUATION_WINDOWS[row.measurement])).items():
                results[world.index].setdefault(name, {})[split] = values
                if trace is not None:
                    traces.setdefault(name, {})[split] = trace
            locate_nees(name, world, estimator, dict(sets), HELD_OUT)
    r_tests = []  # the R test of each seed's held-out split, with the visible-face row's model and scale
    if VISIBLE_FACE_ROW in described and simulated:
        model = rows[0][VISIBLE_FACE_ROW].estimator.measurement
        for world in worlds:
            clock.seed_index = world.index
            loader = world.datamodule("ground_truth", EVALUATION_WINDOWS["cartesian"])._loader(HELD_OUT, train=False)
            r_tests.append(clock("R test", lambda: aspect_table(loader, model, world.noise_scales.get(VISIBLE_FACE_ROW, 1.0))))
    manifests = [world.manifest for world in worlds]
    names = list(dict.fromkeys(s for m in manifests for s in m["splits"]))

    def by_split(values: list[dict]) -> dict[str, list]:
        return {split: [v.get(split) for v in values] for split in names}

    windows = by_split([{s: v["windows"] for s, v in m["splits"].items()} for m in manifests])
    kept = by_split(rounded([clusters_kept(m) for m in manifests]))
    first = manifests[0]
    metrics = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "preset": preset,
        "seed": seed,
        "seeds": data_seeds,
        "init_seeds": init_seeds,
        "precision": precision,
        "data": {"synthetic": data is None, "source": str(first["source"]) if data else f"simulated '{config.simulation}'",
                 "manifest_sha256": manifest_hash(first), "manifest_sha256_per_seed": [manifest_hash(m) for m in manifests],
                 "parameters": conversion_parameters(first),
                 "sequences": {s: v["sequences"] for s, v in first["splits"].items()},
                 "windows": {s: mean_over_seeds(v) for s, v in windows.items()}, "windows_per_seed": windows,
                 "clusters_kept": {s: mean_over_seeds(v) for s, v in kept.items()}, "clusters_kept_per_seed": kept},
        "config": {"study": asdict(config), "estimators": described, "trained": rounded(trained),
                   "position_noise_scale_per_seed": {n: rounded([w.noise_scales.get(n) for w in worlds])
                                                     for n in dict.fromkeys(k for w in worlds for k in w.noise_scales)},
                   "turn_rate_per_seed": {n: rounded([w.turn_rates.get(n) for w in worlds])
                                          for n in dict.fromkeys(k for w in worlds for k in w.turn_rates)}},
        "versions": _versions(),
        "results": combine_seeds([rounded(r) for r in results]),
        "r_test_per_seed": rounded(r_tests),
        "nees_by_aspect_per_seed": rounded(aspect_nees),
    }
    clock.seed_index = 0
    clock("report", lambda: write_report(out, metrics, traces, clock.seconds, clock.per_seed))
    total = time.perf_counter() - started
    timings = {"total_seconds": round(total, 1), "stages": {k: round(v, 1) for k, v in clock.seconds.items()},
               "stages_per_seed": {k: [round(x, 1) for x in v] for k, v in clock.per_seed.items()}}
    write_atomically(out / "timings.json", json.dumps(timings, indent=1, sort_keys=True))
    width = max(map(len, clock.seconds))
    _say("time of each stage, all seeds (each seed's; an untrained row's evaluation of every seed at once counts "
         "as the first's):\n" + "\n".join(
             f"  {stage:<{width}}  {seconds:7.1f} s  ({', '.join(f'{x:.1f}' for x in clock.per_seed[stage])})"
             for stage, seconds in clock.seconds.items()))
    _say(f"done in {total:.0f} s: {out / 'report.md'}")
    return metrics


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="kalmanbench study", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default",
                        help="run size: smoke (2 seeds, about 1 minute, the tests'), default (3 seeds, about 10 "
                             "minutes on 2 shared CPU cores), paper (the paper's sizes; meant for a GPU) "
                             "(default: %(default)s)")
    parser.add_argument("--data",
                        help="a RadarScenes root to use instead of the simulator (default: simulate each seed's "
                             "world into OUT/seed_<data seed>/raw)")
    parser.add_argument("--out", default="study",
                        help="output folder (report.md, metrics.json, figures/) (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="the first seed: seed i (from 0) simulates its world and draws its calibration noise "
                             "with SEED + i, and initialises and trains (weights, data order) with 1000 + SEED + i "
                             "(default: %(default)s)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="how many seeds to run, each its own simulated world and initialisation; the report "
                             "gives each number's mean and range over them (default: the preset's: "
                             + ", ".join(f"{name} {p.seeds}" for name, p in PRESETS.items()) + ")")
    parser.add_argument("--precision", choices=("float32", "float64"), default="float32",
                        help="the dtype every estimator computes in (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch's intra-op threads while the study runs: its work is many small steps, which more "
                             "threads only slow down (on the 2-core VM, shared, 3-6x) (default: %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    from recipes.errors import run_reporting_user_errors

    return run_reporting_user_errors("study", lambda: run_study(args.preset, args.out, args.seed, args.data,
                                                                progress=not args.no_progress, precision=args.precision,
                                                                seeds=args.seeds, threads=args.threads))
