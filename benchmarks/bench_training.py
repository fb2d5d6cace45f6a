"""Training speed on the product's path: ``EstimatorTask`` under a real Lightning ``Trainer``.

What ``kalmanbench fit`` and ``kalmanbench study`` run for KalmanNet and for a Kalman filter or
IMM tuned by gradient descent: the DataModule's batches, the task's training step (rollout of
only what the loss reads, the paper's loss, backward, clipping, Adam), under ``Trainer.fit``.
Each estimator is timed on its fast path and on its torch reference path in the same run
(KalmanNet: the training kernel vs ``native=False``; the KF and the IMM on the recursion operator
with its adjoint, ``kalmanbench::imm_recursion``, where built, vs the step-by-step torch
reference), with the no-grad rollout of the same
batches beside it, and the ratios are printed. Data: windows of the simulator's ``smoke``
corpus converted in a temporary folder (T = 100, up to four points per step).

Usage::

    python benchmarks/bench_training.py                      # batch 32, 3 timed batches each
    python benchmarks/bench_training.py --batch-size 128 --batches 2 --json out.json
"""

from __future__ import annotations

import recipes  # noqa: F401  (first: the product's process settings, as under the kalmanbench command)

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import lightning as L
import torch
from results_io import write_json  # a sibling module: the scripts run from benchmarks/

from datamodules.clusters import RadarClusterDataModule
from datamodules.convert import convert_dataset
from datamodules.simulate import simulate_dataset
from estimators import IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, KalmanNet, rollout
from estimators.imm import DEFAULT_TURN_RATE
from recipes.task import EstimatorTask


def _imm() -> IMM:
    models = [ConstantVelocity(0.5, learnable=True), ConstantAcceleration(0.5, learnable=True),
              ConstantTurn(DEFAULT_TURN_RATE, 0.5, learnable=True), ConstantTurn(-DEFAULT_TURN_RATE, 0.5, learnable=True)]
    return IMM(models=models, learnable_transition=True)


def _reference_path(estimator):
    """The same estimator on its torch reference path (what training ran before the fast ones)."""
    if isinstance(estimator, KalmanNet):
        estimator.native = False
    else:
        estimator.differentiable_sequence = lambda *args: None
    return estimator


ESTIMATORS = {
    "KalmanNet": KalmanNet,
    "IMM-4 (tuned)": _imm,
    "CA Kalman filter (tuned)": lambda: KalmanFilter(ConstantAcceleration(0.5, learnable=True)),
}


class _Timer(L.Callback):
    """Wall time of the training batches after the first (warm-up: kernel load, tape allocation)."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def on_train_batch_start(self, trainer, module, batch, batch_idx) -> None:
        self._start = time.perf_counter()

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        self.times.append(time.perf_counter() - self._start)


def time_fit(make, datamodule, batches: int, reference: bool) -> float:
    """Sequences per second of the training step under ``Trainer.fit`` (first batch excluded)."""
    torch.manual_seed(0)
    estimator = make()
    if reference:
        estimator = _reference_path(estimator)
    timer = _Timer()
    trainer = L.Trainer(max_epochs=1, limit_train_batches=batches + 1, limit_val_batches=0, accelerator="cpu",
                        devices=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, callbacks=[timer], num_sanity_val_steps=0)
    trainer.fit(EstimatorTask(estimator), datamodule=datamodule)
    return datamodule.batch_size / (sum(timer.times[1:]) / len(timer.times[1:]))


@torch.no_grad()
def time_rollout(make, datamodule, batches: int) -> float:
    """Sequences per second of the no-grad rollout (the path of test/predict) of the same batches."""
    estimator = make()
    loader = iter(datamodule.train_dataloader())
    data = [next(loader) for _ in range(batches + 1)]
    rollout(estimator, data[0])
    start = time.perf_counter()
    for batch in data[1:]:
        rollout(estimator, batch)
    return datamodule.batch_size * batches / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-size", type=int, default=32, help="windows per batch (default: %(default)s)")
    parser.add_argument("--batches", type=int, default=3,
                        help="timed training batches per estimator and path (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    parser.add_argument("--preset", default="default", help="simulation preset of the data (default: 377 training windows)")
    parser.add_argument("--json", help="also write the results here (default: not written)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        raw = simulate_dataset(Path(tmp) / "raw", preset=args.preset, seed=0)
        convert_dataset(raw, Path(tmp) / "clusters", window=100)
        datamodule = RadarClusterDataModule(str(Path(tmp) / "clusters"), batch_size=args.batch_size, generate=False,
                                            pin_memory=False)
        datamodule.setup("fit")
        rows = []
        for name, make in ESTIMATORS.items():
            fast = time_fit(make, datamodule, args.batches, reference=False)
            reference = time_fit(make, datamodule, args.batches, reference=True)
            inference = time_rollout(make, datamodule, args.batches)
            rows.append({"estimator": name, "train_fast_seq_per_s": fast, "train_reference_seq_per_s": reference,
                         "speedup": fast / reference, "rollout_no_grad_seq_per_s": inference,
                         "train_cost_vs_rollout": inference / fast})
            print(f"{name:26s} train {fast:8.1f} seq/s (reference path {reference:7.1f}, x{fast / reference:5.1f}); "
                  f"no-grad rollout {inference:8.1f} seq/s, a training step costs {inference / fast:5.1f}x it", flush=True)
    result = {"benchmark": "bench_training", "batch_size": args.batch_size, "batches": args.batches,
              "threads": args.threads, "machine": platform.machine(), "torch": torch.__version__, "rows": rows}
    print(json.dumps(result, indent=1))
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
