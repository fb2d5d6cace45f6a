"""The study, end to end: data -> KalmanNet and a tuned IMM trained -> every estimator evaluated -> report.

Reproduces the evaluation protocol of Mehrfard et al. (2024), "Performance Evaluation of Deep
Learning-Based State Estimation: A Comparative Study of KalmanNet": KalmanNet trained on radar
clusters, compared with an untuned IMM on an ``eight`` and a ``follow`` drive by RMSE, MAE, σ,
NEES, NIS and covariance volume; plus the rows the paper lacked: a CA Kalman filter, an IMM
tuned by gradient descent through the same trainer, and an oracle that is told the true
manoeuvre (the floor).

    kalmanbench study --preset default --out study           # synthetic data, ~5 minutes on 2 cores
    kalmanbench study --data /path/to/RadarScenes --out real  # a real RadarScenes copy
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import lightning as L
import torch

from datamodules.clusters import RadarClusterDataModule, read_manifest
from estimators import IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, KalmanNet, OracleFilter
from estimators.imm import DEFAULT_TURN_RATE
from recipes.task import EstimatorTask

HELD_OUT, SCENES = "validation", ("eight", "follow")


@dataclass(frozen=True)
class StudyPreset:
    """Sizes of one study run."""

    simulation: str  # datamodules.simulate preset
    window: int  # K
    batch_size: int
    kalmannet_epochs: int
    imm_epochs: int
    imm_batches_per_epoch: int | None  # the tuned IMM trains on this many batches an epoch (None: all)
    learning_rate: float = 1e-3
    imm_learning_rate: float = 2e-2


PRESETS = {
    "smoke": StudyPreset("smoke", window=100, batch_size=8, kalmannet_epochs=2, imm_epochs=1, imm_batches_per_epoch=1),
    "default": StudyPreset("default", window=100, batch_size=32, kalmannet_epochs=15, imm_epochs=1, imm_batches_per_epoch=6),
    "paper": StudyPreset("paper", window=100, batch_size=32, kalmannet_epochs=60, imm_epochs=3, imm_batches_per_epoch=None),
}


def estimators(seed: int) -> dict[str, tuple[torch.nn.Module, bool]]:
    """The estimators under study: name -> (estimator, trained by ``fit``)."""
    torch.manual_seed(seed)  # KalmanNet's initial weights

    def imm(learnable: bool) -> IMM:
        models = [ConstantVelocity(0.5, learnable=learnable), ConstantAcceleration(0.5, learnable=learnable),
                  ConstantTurn(DEFAULT_TURN_RATE, 0.5, learnable=learnable), ConstantTurn(-DEFAULT_TURN_RATE, 0.5, learnable=learnable)]
        return IMM(models=models, learnable_transition=learnable)

    return {
        "KalmanNet": (KalmanNet(), True),
        "IMM": (imm(False), False),
        "CA Kalman filter": (KalmanFilter(ConstantAcceleration(0.5)), False),
        "IMM (tuned)": (imm(True), True),
        "Oracle": (OracleFilter(), False),
    }


def _say(message: str) -> None:
    print(f"[study {time.strftime('%H:%M:%S')}] {message}", flush=True)


def manifest_hash(manifest: dict) -> str:
    """sha256 of the data manifest's content with its file paths left out, so the same data
    converted into another folder hashes the same."""
    content = {k: v for k, v in manifest.items() if k not in ("source", "mounting_source")}
    parameters = dict(content.get("parameters", {}))
    if "noise_source" in parameters:
        parameters["noise_source"] = Path(str(parameters["noise_source"])).name
    content["parameters"] = parameters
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


def prepare_data(out: Path, preset: StudyPreset, seed: int, data: str | None) -> Path:
    """Simulate (or take ``data``, a RadarScenes root) and convert; both steps resumable."""
    from datamodules.convert import convert_dataset
    from datamodules.simulate import simulate_dataset

    if data is None:
        raw = out / "raw"
        if not (raw / "data" / "sequences.json").is_file() and not (raw / "sequences.json").is_file():
            _say(f"simulating the '{preset.simulation}' corpus (seed {seed}) into {raw}")
            simulate_dataset(raw, preset=preset.simulation, seed=seed)
    else:
        raw = Path(data)
    clusters = out / "clusters"
    _say(f"converting {raw} to radar-cluster windows (K = {preset.window}) in {clusters}")
    convert_dataset(raw, clusters, window=preset.window, workers=min(2, os.cpu_count() or 1))
    return clusters


def _trainer(out: Path, name: str, epochs: int, batches: int | None, progress: bool) -> L.Trainer:
    return L.Trainer(
        max_epochs=epochs, limit_train_batches=batches if batches is not None else 1.0, accelerator="auto",
        devices=1, logger=L.pytorch.loggers.CSVLogger(out / "logs", name=name.replace(" ", "_")),
        enable_checkpointing=False, enable_progress_bar=progress, enable_model_summary=False,
        log_every_n_steps=5, num_sanity_val_steps=0, deterministic=True)


def run_study(preset: str = "default", out: str | Path = "study", seed: int = 0, data: str | None = None,
              progress: bool = True) -> dict:
    """Run the whole study; writes ``out/report.md``, ``out/metrics.json``, ``out/figures/``.

    Returns the metrics.json content.
    """
    from recipes.report import scene_traces, write_report

    if preset not in PRESETS:
        raise ValueError(f"preset: {preset!r}, expected one of {sorted(PRESETS)}")
    config = PRESETS[preset]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    clusters = prepare_data(out, config, seed, data)
    manifest = read_manifest(str(clusters))
    splits = [s for s in (HELD_OUT, *SCENES) if manifest["splits"].get(s, {}).get("windows", 0) > 0]
    simulated = data is None or manifest["targets"]["centroid"] == 0
    datamodule = RadarClusterDataModule(str(clusters), batch_size=config.batch_size, seed=seed, generate=False,
                                        test_splits=splits, pin_memory=False)
    results, traces, trained = {}, {}, {}
    under_test = estimators(seed)
    described = {n: repr(e) for n, (e, _) in under_test.items()}
    for name, (estimator, fit) in under_test.items():
        if name == "Oracle" and not simulated:
            _say("no ground-truth acceleration in this data: the oracle row is left out")
            continue
        task = EstimatorTask(estimator, learning_rate=config.imm_learning_rate if "IMM" in name else config.learning_rate,
                             test_names=splits)
        if fit:
            epochs = config.kalmannet_epochs if name == "KalmanNet" else config.imm_epochs
            batches = None if name == "KalmanNet" else config.imm_batches_per_epoch
            _say(f"training {name}: {epochs} epoch(s) on {manifest['splits']['train']['windows']} training windows")
            L.seed_everything(seed, workers=True, verbose=False)
            _trainer(out, name, epochs, batches, progress).fit(task, datamodule=datamodule)
            (out / "checkpoints").mkdir(exist_ok=True)
            torch.save(task.estimator.state_dict(), out / "checkpoints" / f"{name.replace(' ', '_')}.pt")
            trained[name] = {"epochs": epochs, "batches_per_epoch": batches, "steps": task.global_step,
                             "skipped_steps": task.skipped_steps}
        _say(f"evaluating {name} on {', '.join(splits)}")
        _trainer(out, name, 1, None, progress).test(task, datamodule=datamodule, verbose=False)
        results[name] = task.test_results
        traces[name] = {scene: scene_traces(task.estimator, datamodule, scene) for scene in SCENES if scene in splits}
    metrics = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "preset": preset,
        "seed": seed,
        "data": {"synthetic": data is None, "source": str(manifest["source"]) if data else f"simulated '{config.simulation}'",
                 "manifest_sha256": manifest_hash(manifest),
                 "windows": {s: v["windows"] for s, v in manifest["splits"].items()}},
        "config": {"study": asdict(config), "estimators": described,
                   "trained": trained},
        "versions": _versions(),
        "results": _rounded(results),
    }
    write_report(out, metrics, traces)
    _say(f"done in {time.perf_counter() - started:.0f} s: {out / 'report.md'}")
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
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    try:
        run_study(args.preset, args.out, args.seed, args.data, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as err:
        print(f"kalmanbench study: error: {err}", file=sys.stderr)
        return 1
    return 0
