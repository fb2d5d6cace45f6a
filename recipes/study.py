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

    kalmanbench study --preset default --out study           # synthetic data, ~5 minutes on 2 cores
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
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import lightning as L
import torch
from tensordict import TensorDictBase

from datamodules.clusters import RadarClusterDataModule, continuous_tracks, read_manifest
from estimators import (IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, KalmanNet, OracleFilter,
                        PositionVelocity, RadarDetection, keys)
from estimators.baseline import MeasurementBaseline
from estimators.imm import DEFAULT_TURN_RATE
from estimators.metrics import EstimationMetrics
from estimators.rollout import rollout
from recipes.task import TARGET_KEYS, EstimatorTask, class_name

SCENES = ("eight", "follow")
# The evaluation sets, in report order. Table I is the held-out split against centroid
# targets (as the paper could have it); "validation" is the same windows against the true
# centre, where consistency can be measured; the drives are continuous tracks (as the paper
# shows them) and, beside them, the K-step windows the filters restart on.
HELD_OUT_CENTROID, HELD_OUT, CALIBRATION = "validation_centroid", "validation", "calibration"
CONTINUOUS = {scene: f"{scene}_continuous" for scene in SCENES}
# The filters on the raw detections (RadarDetection; the others take the Cartesian pre-fit).
DETECTION_ROWS = ("IMM (raw detections)", "CA EKF (raw detections)")
DETECTION_BATCH_SIZE = 512  # windows per evaluation batch of those rows (their torch step costs per step)
# The filters whose consistency the calibration control checks (the others: see the report).
CALIBRATED = ("Measurement", "CA Kalman filter", "IMM", "IMM (tuned)", "Oracle", *DETECTION_ROWS)


@dataclass(frozen=True)
class StudyPreset:
    """Sizes of one study run."""

    simulation: str  # datamodules.simulate preset
    window: int  # K
    batch_size: int
    kalmannet_epochs: int  # at most; early stopping on the validation loss
    imm_epochs: int  # at most, for the tuned IMM
    patience: int  # epochs without a better validation loss before training stops
    imm_batch_size: int  # the tuned IMM's batches
    learning_rate: float = 1e-3
    # Adam moves each log-noise and transition logit by about this much a step; at 2e-2 the
    # tuned IMM's validation loss still fell linearly after 30 epochs of 3 steps.
    imm_learning_rate: float = 0.1


PRESETS = {
    "smoke": StudyPreset("smoke", window=100, batch_size=8, kalmannet_epochs=2, imm_epochs=2, patience=1, imm_batch_size=16),
    "default": StudyPreset("default", window=100, batch_size=32, kalmannet_epochs=30, imm_epochs=30, patience=2, imm_batch_size=32),
    "paper": StudyPreset("paper", window=100, batch_size=32, kalmannet_epochs=100, imm_epochs=50, patience=4, imm_batch_size=32),
}


@dataclass
class Row:
    """One estimator of the study: how it is made and what it is trained on (if at all)."""

    estimator: torch.nn.Module
    trained_on: str | None = None  # "centroid" or "ground_truth" targets; None: not trained
    needs_truth: bool = False  # reads the true acceleration (only simulated data have it)
    measurement: str = "cartesian"  # what it is fed: the Cartesian pre-fit or the raw "detections"


def _imm(learnable: bool, measurement=None) -> IMM:
    models = [ConstantVelocity(0.5, learnable=learnable), ConstantAcceleration(0.5, learnable=learnable),
              ConstantTurn(DEFAULT_TURN_RATE, 0.5, learnable=learnable), ConstantTurn(-DEFAULT_TURN_RATE, 0.5, learnable=learnable)]
    return IMM(models=models, learnable_transition=learnable, measurement=measurement)


def estimators(seed: int) -> dict[str, Row]:
    """The estimators under study, in report order."""
    torch.manual_seed(seed)  # KalmanNet's initial weights
    return {
        "Measurement": Row(MeasurementBaseline()),
        "KalmanNet": Row(KalmanNet(), trained_on="centroid"),
        "IMM": Row(_imm(False)),
        "CA Kalman filter": Row(KalmanFilter(ConstantAcceleration(0.5))),
        # Tuned against the true centre: against centroid targets (which the measurement all but
        # equals) the noise grows without bound and the IMM learns to follow the measurement.
        "IMM (tuned)": Row(_imm(True), trained_on="ground_truth"),
        "Oracle": Row(OracleFilter(), needs_truth=True),
        "KalmanNet (centre targets)": Row(KalmanNet(), trained_on="ground_truth"),
        # The same models without the converter's pre-fit: each selected detection an EKF update.
        DETECTION_ROWS[0]: Row(_imm(False, RadarDetection()), measurement="detections"),
        DETECTION_ROWS[1]: Row(KalmanFilter(ConstantAcceleration(0.5), RadarDetection()), measurement="detections"),
    }


def _say(message: str) -> None:
    print(f"[study {time.strftime('%H:%M:%S')}] {message}", flush=True)


class Stopwatch:
    """Wall time of each stage, in the order they ran."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def __call__(self, stage: str, work: Callable):
        start = time.perf_counter()
        result = work()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start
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

    Returns ``{"centroid": ..., "ground_truth": ...}``: train and validation against the
    cluster centroid (the reproduction: what real data allows) and against the object's
    centre (only simulated data have it; a real source gives its centroids in both).
    """
    from datamodules.convert import convert_dataset
    from datamodules.simulate import simulate_dataset

    if data is None:
        raw = out / "raw"
        _say(f"simulating the '{preset.simulation}' corpus (seed {seed}) into {raw} (kept if it is there already)")
        try:  # reuses a finished simulation of the same preset and seed, refuses any other
            clock("simulate", lambda: simulate_dataset(raw, preset=preset.simulation, seed=seed))
        except FileExistsError as err:
            raise FileExistsError(f"{err}; this study asks for preset {preset.simulation!r}, seed {seed}: "
                                  "use another --out, or that preset and seed") from None
    else:
        raw = Path(data)
    converted = {}
    # A real source has no ground truth: its one conversion serves as both.
    for targets in ("centroid", "ground_truth") if data is None else ("centroid",):
        path = out / ("clusters" if targets == "ground_truth" else "clusters_centroid")
        _say(f"converting {raw} to radar-cluster windows (K = {preset.window}, {targets} targets) in {path}")
        clock(f"convert ({targets})", lambda: convert_dataset(raw, path, window=preset.window, targets=targets,
                                                               workers=min(2, os.cpu_count() or 1)))
        converted[targets] = path
    converted.setdefault("ground_truth", converted["centroid"])
    return converted


def calibration_batch(batch: TensorDictBase, generator: torch.Generator, measurement=None) -> TensorDictBase:
    """The same windows with every real point replaced by ``h(truth)`` + noise drawn from its own R.

    A filter whose models are right is consistent on these (NEES about 4): the control that
    says what the real measurements' NEES measures. Needs the true position and velocity.
    ``measurement`` is the points' model (default the Cartesian ``(x, y, vx, vy)``).
    """
    if not batch.get(keys.TARGET_MASK)[..., :4][batch.get(keys.STEP_MASK)].all():
        raise ValueError(f"key {keys.TARGET_MASK!r}: the calibration control needs the true position and velocity at every step")
    model = measurement if measurement is not None else PositionVelocity()
    z, R, mask = batch.get(keys.MEASUREMENT_Z), batch.get(keys.MEASUREMENT_R), batch.get(keys.MEASUREMENT_MASK)
    eye = torch.eye(z.shape[-1], dtype=torch.float64)
    cholesky = torch.linalg.cholesky(torch.where(mask[..., None, None], R.double(), eye))
    noise = (cholesky @ torch.randn(z.shape, generator=generator, dtype=torch.float64).unsqueeze(-1)).squeeze(-1)
    truth = batch.get(keys.TARGET_STATE)[..., None, :].double().expand(*z.shape[:-1], keys.STATE_DIM)
    clean = model.h(truth, {k: batch.get(k).double() for k in model.context_keys})
    noisy = clean + model.residual(clean + noise, clean)  # angles wrapped
    synthetic = torch.where(mask[..., None], noisy, z.double()).to(z.dtype)
    return batch.clone().set(keys.MEASUREMENT_Z, synthetic)


@torch.no_grad()
def evaluate(estimator: torch.nn.Module, batches: Iterable[TensorDictBase], keep_traces: bool = False):
    """The metrics of ``estimator`` rolled out over ``batches`` (what ``kalmanbench test``
    computes), and with ``keep_traces`` the per-step arrays of the figures (else None)."""
    from recipes.report import scene_traces, step_arrays

    metric, parts = EstimationMetrics(keep_traces=keep_traces), []
    for batch in batches:
        out = rollout(estimator, batch).update(batch.select(*TARGET_KEYS, "meta", strict=False))
        metric.update(out)
        if keep_traces:
            parts.append(step_arrays(out))
    return metric.compute(), (scene_traces(parts, metric) if keep_traces else None)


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


def run_study(preset: str = "default", out: str | Path = "study", seed: int = 0, data: str | None = None,
              progress: bool = True, precision: str = "float32") -> dict:
    """Run the whole study; writes ``out/report.md``, ``out/metrics.json``, ``out/figures/``.

    ``precision`` is the dtype every estimator computes in (``float32`` or ``float64``).
    Returns the metrics.json content.
    """
    from recipes.report import write_atomically, write_report

    if preset not in PRESETS:
        raise ValueError(f"preset: {preset!r}, expected one of {sorted(PRESETS)}")
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision: {precision!r}, expected 'float32' or 'float64'")
    config, dtype = PRESETS[preset], getattr(torch, precision)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clock, started = Stopwatch(), time.perf_counter()
    converted = prepare_data(out, config, seed, data, clock)
    manifest = read_manifest(str(converted["ground_truth"]))
    simulated = manifest["targets"]["ground_truth"] > 0
    scenes = [s for s in SCENES if manifest["splits"].get(s, {}).get("windows", 0) > 0]

    made: dict[tuple, RadarClusterDataModule] = {}

    def datamodule(targets: str, batch_size: int, measurement: str = "cartesian") -> RadarClusterDataModule:
        """One checked data module per (targets, batch size, measurement form), shared by training and evaluation."""
        key = (targets, batch_size, measurement)
        if key not in made:
            made[key] = RadarClusterDataModule(str(converted[targets]), batch_size=batch_size, seed=seed, generate=False,
                                               test_splits=[HELD_OUT, *scenes], pin_memory=False, precision=precision,
                                               measurement=measurement)
            made[key].setup("test")
        return made[key]

    def evaluation_sets(measurement: str, model, batch_size: int) -> dict[str, Callable]:
        """Each evaluation split's batches, with the measurement in the form ``measurement``."""
        centroid, truth = (datamodule(t, batch_size, measurement) for t in ("centroid", "ground_truth"))
        sets = {
            HELD_OUT_CENTROID: lambda: centroid._loader(HELD_OUT, train=False),
            **({HELD_OUT: lambda: truth._loader(HELD_OUT, train=False)} if simulated else {}),
            **{scene: (lambda s=scene: truth._loader(s, train=False)) for scene in scenes},
            **{CONTINUOUS[scene]: (lambda s=scene: [continuous_tracks(str(converted["ground_truth"]), s, dtype,
                                                                      measurement=measurement)]) for scene in scenes},
        }
        if simulated:
            def calibration():
                generator = torch.Generator().manual_seed(seed)
                return (calibration_batch(b, generator, model) for b in truth._loader(HELD_OUT, train=False))
            sets[CALIBRATION] = calibration
        return sets

    # The filters on raw detections run the torch step (the kernels compute the Cartesian model
    # only), whose cost is per step: they get larger batches (windows are independent).
    batch_sets = {"cartesian": evaluation_sets("cartesian", None, config.batch_size),
                  "detections": evaluation_sets("detections", RadarDetection(), DETECTION_BATCH_SIZE)}

    rows = estimators(seed)
    results, traces, trained, described = {}, {}, {}, {}
    for name, row in rows.items():
        if (row.needs_truth or row.trained_on == "ground_truth") and not simulated:
            _say(f"no ground truth in this data: the {name!r} row is left out")
            continue
        estimator = row.estimator.double() if precision == "float64" else row.estimator
        described[name] = repr(estimator)
        if row.trained_on is not None:
            imm = isinstance(estimator, IMM)
            dm = datamodule(row.trained_on, config.imm_batch_size if imm else config.batch_size)
            task = EstimatorTask(estimator, learning_rate=config.imm_learning_rate if imm else config.learning_rate,
                                 precision=precision)
            epochs = config.imm_epochs if imm else config.kalmannet_epochs
            _say(f"training {name} against {row.trained_on} targets: up to {epochs} epoch(s) on "
                 f"{manifest['splits']['train']['windows']} training windows, early stopping on the validation loss")
            L.seed_everything(seed, workers=True, verbose=False)
            trained[name] = {"targets": row.trained_on,
                             **clock(f"train {name}", lambda: train(out, name, task, dm, epochs, config.patience, progress))}
            estimator = task.estimator
        estimator.eval()
        _say(f"evaluating {name}")
        results[name] = {}
        for split, make in batch_sets[row.measurement].items():
            if (split == CALIBRATION and name not in CALIBRATED) or (row.needs_truth and split == HELD_OUT_CENTROID):
                continue
            keep = split in CONTINUOUS.values()
            results[name][split], trace = clock(f"evaluate {name}", lambda: evaluate(estimator, make(), keep_traces=keep))
            if trace is not None:
                traces.setdefault(name, {})[split] = trace
    metrics = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "preset": preset,
        "seed": seed,
        "precision": precision,
        "data": {"synthetic": data is None, "source": str(manifest["source"]) if data else f"simulated '{config.simulation}'",
                 "manifest_sha256": manifest_hash(manifest), "parameters": conversion_parameters(manifest),
                 "windows": {s: v["windows"] for s, v in manifest["splits"].items()}},
        "config": {"study": asdict(config), "estimators": described, "trained": _rounded(trained)},
        "versions": _versions(),
        "results": _rounded(results),
    }
    clock("report", lambda: write_report(out, metrics, traces, clock.seconds))
    total = time.perf_counter() - started
    timings = {"total_seconds": round(total, 1), "stages": {k: round(v, 1) for k, v in clock.seconds.items()}}
    write_atomically(out / "timings.json", json.dumps(timings, indent=1, sort_keys=True))
    _say(f"done in {total:.0f} s: {out / 'report.md'}")
    return metrics


def _rounded(value):
    """Four significant digits: the report prints exactly these numbers."""
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, float):
        return float(f"{value:.4g}") if value == value else None
    return value


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="kalmanbench study", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default")
    parser.add_argument("--data", help="a RadarScenes root to use instead of the simulator")
    parser.add_argument("--out", default="study", help="output folder (report.md, metrics.json, figures/)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--precision", choices=("float32", "float64"), default="float32",
                        help="the dtype every estimator computes in")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    from recipes.cli import run_reporting_user_errors

    return run_reporting_user_errors("study", lambda: run_study(args.preset, args.out, args.seed, args.data,
                                                                progress=not args.no_progress, precision=args.precision))
