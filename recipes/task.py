"""One LightningModule for every estimator: training is rollout + loss, evaluation the metrics.

The estimator is injected, so a YAML ``class_path`` swaps the Kalman filter, the IMM and
KalmanNet without touching the trainer. An estimator with nothing to learn refuses ``fit``
unless its noise intensities (or the IMM's transition matrix) are marked learnable; then
``fit`` tunes them by gradient descent through the same loop that trains KalmanNet.
"""

from __future__ import annotations

import math

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_warn
from tensordict import TensorDictBase

from estimators import keys
from estimators.base import Estimator
from estimators.losses import DistanceWeightedLoss, InnovationLoss
from estimators.metrics import EstimationMetrics
from estimators.rollout import rollout
from recipes.checkpoints import AtomicCheckpointIO

# What the loss and the metrics read beside the estimator's outputs (the step NIS fuses the
# step's measurement points).
TARGET_KEYS = ("target", keys.STEP_MASK, "measurement", keys.IS_INIT)


def class_name(obj) -> str:
    """``module.QualName`` of ``obj``'s class."""
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


# Hyper-parameters a resumed ``fit`` must share with its checkpoint: Adam's restored state
# carries the learning rate and weight decay it was trained with, so a new value would be
# ignored without a word. ``test_names`` (which splits are tested) may change.
RESUME_HYPERPARAMETERS = ("learning_rate", "weight_decay", "max_grad_norm", "precision")


def refuse_changed_hyperparameters(where: str, saved: dict, wanted: dict) -> None:
    """Refuse resuming ``fit`` from a checkpoint (``where``: how to name it) whose
    hyper-parameters ``saved`` differ from this run's ``wanted``, naming each, old and new."""
    changed = [(name, saved[name], wanted[name]) for name in RESUME_HYPERPARAMETERS
               if name in saved and name in wanted and saved[name] != wanted[name]]
    if changed:
        listed = ", ".join(f"{name} {old!r} -> {new!r}" for name, old, new in changed)
        raise ValueError(f"resuming {where} with other hyper-parameters than it was trained with ({listed}): a "
                         "resumed run would go on with the checkpoint's (Adam's restored state holds them), so "
                         "resume with the checkpoint's values, or train a new run (without --ckpt_path) with these")


def results_table(results: dict[str, dict[str, float]]) -> str:
    """One text table of metrics by split: a row per metric, a column per split."""
    splits = list(results)
    names = list(dict.fromkeys(name for result in results.values() for name in result))
    width = max(map(len, names), default=6)
    lines = [f"{'metric':<{width}}  " + "  ".join(f"{split:>12}" for split in splits)]
    lines += [f"{name:<{width}}  " + "  ".join(f"{results[split].get(name, float('nan')):>12.4g}" for split in splits)
              for name in names]
    return "\n".join(lines)


class EstimatorTask(L.LightningModule):
    """Train and evaluate an :class:`~estimators.base.Estimator` on ``[B, K]`` window batches.

    Args:
        estimator: the estimator (``class_path`` in a recipe).
        loss: the training loss (default: the paper's distance-weighted position MSE,
            masked over padded steps; ``estimators.losses.InnovationLoss``: the filter's
            negative log-likelihood of its measurements, which needs no target state).
        learning_rate: Adam's learning rate (the paper trains with Adam).
        weight_decay: Adam's weight decay.
        max_grad_norm: gradient-norm clipping bound (None: no clipping). A step whose loss
            or gradient is not finite is skipped on every rank, and counted.
        precision: ``float32`` or ``float64``: the estimator computes in this dtype
            (linked to the DataModule's in the CLI).
        warmup_steps: optimiser steps over which the learning rate ramps linearly up to
            ``learning_rate`` (from ``learning_rate / warmup_steps``); 0: none. Adam's first
            step moves every weight by about the learning rate, all in the direction of its
            gradient's sign: from KalmanNet's zero initial gain that can jump to an unstable
            closed loop whose every later gradient is non-finite (one of ten initialisations
            of the study's default data at 1e-3, measured).
        test_names: names of the test dataloaders, for metric names (linked to the
            DataModule's ``test_splits`` in the CLI).
        parameter_learning_rates: learning rates of their own for the parameters whose name
            ends with a key, e.g. ``{"omega": 0.01}``: Adam moves every parameter by about its
            learning rate a step, and a turn rate in rad/s wants smaller steps than a log noise
            std (at 0.1 the tuned IMM's learned turn rates went anywhere from 0.09 to 1.5
            rad/s across three seeds; at 0.01 they agree at 0.47-0.53).

    Example:
        >>> from estimators import KalmanNet
        >>> task = EstimatorTask(KalmanNet())
        >>> sum(p.numel() for p in task.parameters() if p.requires_grad)
        187788
    """

    # The CheckpointIO a trainer of this task writes with (the command line's and the study's):
    # checkpoints whole or absent, and a file that is not one refused by name.
    CHECKPOINT_IO = AtomicCheckpointIO

    def __init__(
        self,
        estimator: Estimator,
        loss: DistanceWeightedLoss | InnovationLoss | None = None,
        learning_rate: float = 1e-3,
        weight_decay: float = 0.0,
        max_grad_norm: float | None = 1.0,
        precision: str = "float32",
        test_names: list[str] | None = None,
        warmup_steps: int = 0,
        parameter_learning_rates: dict[str, float] | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(estimator, Estimator):
            raise TypeError(f"estimator: expected an estimators.Estimator, got {type(estimator).__name__}")
        if precision not in ("float32", "float64"):
            raise ValueError(f"precision: {precision!r}, expected 'float32' or 'float64'")
        self.save_hyperparameters(ignore=["estimator", "loss"])
        # Which estimator the weights are of: a checkpoint of another class is refused by name.
        self.hparams["estimator_class"] = class_name(estimator)
        self.estimator = estimator.double() if precision == "float64" else estimator
        self.loss = loss if loss is not None else DistanceWeightedLoss(step_mask_key=keys.STEP_MASK)
        if hasattr(self.loss, "check_estimator"):  # a loss that only some estimators can train on
            self.loss.check_estimator(estimator)
        self.learning_rate, self.weight_decay, self.max_grad_norm = learning_rate, weight_decay, max_grad_norm
        if isinstance(warmup_steps, bool) or not isinstance(warmup_steps, int) or warmup_steps < 0:
            raise ValueError(f"warmup_steps: {warmup_steps!r}, expected an integer >= 0 (optimiser steps; 0: no warm-up)")
        self.warmup_steps = warmup_steps
        self.parameter_learning_rates = dict(parameter_learning_rates or {})
        for suffix, rate in self.parameter_learning_rates.items():
            if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not rate > 0:
                raise ValueError(f"parameter_learning_rates[{suffix!r}]: {rate!r}, expected a number > 0")
        self.test_names = list(test_names) if test_names else ["test"]
        self.automatic_optimization = False  # finite guards and clipping need the step in hand
        self.val_metrics = EstimationMetrics.for_estimator(estimator)
        self.test_metrics = torch.nn.ModuleList(EstimationMetrics.for_estimator(estimator, keep_traces=True)
                                                for _ in self.test_names)
        self.test_results: dict[str, dict[str, float]] = {}
        self.skipped_steps = 0
        self._epoch_skipped: dict[str, int] = {}  # this epoch's skipped optimiser steps, by what was non-finite
        self._epoch_batches = 0

    def learnable_parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in self.estimator.parameters() if p.requires_grad]

    def setup(self, stage: str) -> None:
        if stage == "fit" and not self.learnable_parameters():
            name = type(self.estimator).__name__
            raise ValueError(
                f"{name} has nothing to learn, so `fit` would do nothing. Mark its noise learnable "
                "(motion models' `learnable: true`; for the IMM also `learnable_transition: true`) to tune "
                "it by gradient descent, or run `kalmanbench validate|test` instead.")
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        measurement = getattr(self.estimator, "measurement", None)
        measurement_dim = keys.MEASUREMENT_DIM if measurement is None else measurement.dim
        for name, expected in (("measurement_dim", measurement_dim), ("state_dim", keys.STATE_DIM)):
            found = getattr(datamodule, name, expected)
            if found != expected:
                model = "" if measurement is None else f" ({type(measurement).__name__})"
                raise ValueError(f"dataset/estimator schema mismatch: the dataset's {name} is {found}, "
                                 f"the estimator{model} expects {expected}; for raw detections use "
                                 "data.measurement: detections with a RadarDetection measurement model")

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """Before the weights are loaded: a checkpoint of another estimator class, or whose
        weights do not fit this estimator, is refused naming both; a resumed ``fit`` whose
        hyper-parameters differ from the checkpoint's is refused naming each (old and new)."""
        trainer = self._trainer
        path = getattr(trainer, "ckpt_path", None) if trainer is not None else None
        where = f"checkpoint {str(path)!r}" if path else "the checkpoint"
        saved = checkpoint.get("hyper_parameters") or {}
        mine = class_name(self.estimator)
        theirs = saved.get("estimator_class")
        if theirs is not None and theirs != mine:
            raise ValueError(f"{where} holds the weights of estimator class {theirs}, but the recipe's estimator is "
                             f"{mine}: use a checkpoint saved with {mine}, or set model.estimator to {theirs}")
        own, loaded = self.state_dict(), checkpoint.get("state_dict") or {}
        missing = [k for k in own if k not in loaded]
        unexpected = [k for k in loaded if k not in own]
        reshaped = [f"{k} {tuple(loaded[k].shape)} (expected {tuple(own[k].shape)})" for k in own
                    if k in loaded and hasattr(loaded[k], "shape") and tuple(loaded[k].shape) != tuple(own[k].shape)]
        if reshaped or (self.strict_loading and (missing or unexpected)):
            found = "; ".join(part for part in (
                f"missing {missing[:3]}{' ...' if len(missing) > 3 else ''}" if missing else "",
                f"unexpected {unexpected[:3]}{' ...' if len(unexpected) > 3 else ''}" if unexpected else "",
                f"other shapes: {', '.join(reshaped[:3])}{' ...' if len(reshaped) > 3 else ''}" if reshaped else "") if part)
            raise ValueError(f"{where} does not fit the recipe's {mine} ({found}): it was saved with another "
                             f"estimator{f' ({theirs})' if theirs else ''} or another configuration of it")
        if trainer is not None and trainer.state.fn == "fit":
            refuse_changed_hyperparameters(where, saved, dict(self.hparams))

    def configure_optimizers(self):
        groups: dict[float, list] = {}
        for name, p in self.estimator.named_parameters():
            if p.requires_grad:
                suffix = next((s for s in self.parameter_learning_rates if name.endswith(s)), None)
                groups.setdefault(self.parameter_learning_rates.get(suffix, self.learning_rate), []).append(p)
        return torch.optim.Adam([{"params": params, "lr": rate} for rate, params in groups.items()], lr=self.learning_rate,
                                weight_decay=self.weight_decay)

    def forward(self, batch: TensorDictBase, out_keys=None) -> TensorDictBase:
        """Roll the estimator over a ``[B, K]`` batch; outputs (``out_keys``, default all) beside
        the batch's targets."""
        return rollout(self.estimator, batch, out_keys=out_keys).update(batch.select(*TARGET_KEYS, strict=False))

    def _all_ranks(self, decision: bool) -> bool:
        return bool(self.trainer.strategy.reduce_boolean_decision(decision, all=True))

    def on_train_epoch_start(self) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if hasattr(datamodule, "set_epoch"):  # each epoch its own shuffle order
            datamodule.set_epoch(self.current_epoch)
        self._epoch_skipped = {}
        self._epoch_batches = 0

    def training_step(self, batch: TensorDictBase, batch_idx: int):
        optimiser = self.optimizers()
        # Only what the loss reads: KalmanNet then trains on its kernel, without implied covariances.
        loss = self.loss(self(batch, out_keys=getattr(self.loss, "estimate_keys", None)))
        if not self._all_ranks(math.isfinite(loss.item())):
            return self._skip("loss")
        optimiser.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        params = self.learnable_parameters()
        if self.max_grad_norm is not None:
            norm = torch.nn.utils.clip_grad_norm_(params, self.max_grad_norm, error_if_nonfinite=False)
        else:
            norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None]))
        if not self._all_ranks(math.isfinite(norm.item())):
            optimiser.zero_grad(set_to_none=True)
            return self._skip("gradient")
        if self.warmup_steps:  # the learning rate ramps up linearly over the first warmup_steps steps
            for group in getattr(optimiser, "optimizer", optimiser).param_groups:
                base = group.setdefault("base_lr", group["lr"])  # each group ramps to its own rate
                group["lr"] = base * min(1.0, (self.global_step + 1) / self.warmup_steps)
        optimiser.step()
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=batch.batch_size[0])
        self.log("train/grad_norm", norm.detach(), batch_size=batch.batch_size[0])
        return loss.detach()

    def _skip(self, what: str) -> None:
        self.skipped_steps += 1
        self._epoch_skipped[what] = self._epoch_skipped.get(what, 0) + 1
        self.log("train/skipped_steps", float(self.skipped_steps))
        self.print(f"step {self.global_step}: non-finite {what}, optimiser step skipped")
        return None

    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        self._epoch_batches += 1

    def on_train_epoch_end(self) -> None:
        """An epoch whose every optimiser step was skipped trained nothing: an error naming the
        estimator, not a run that ends well with untrained weights; some skipped: a warning."""
        skipped = sum(self._epoch_skipped.values())
        if not skipped:
            return
        reasons = ", ".join(f"{count} non-finite {what}" for what, count in self._epoch_skipped.items())
        name = class_name(self.estimator)
        if skipped >= self._epoch_batches:
            raise ValueError(
                f"{name}: every optimiser step of epoch {self.current_epoch} was skipped ({reasons} of {self._epoch_batches} "
                "batches): nothing was trained. Check the data for non-finite or implausible values "
                "(kalmanbench data convert reports what it drops), or lower model.learning_rate")
        rank_zero_warn(f"{name}: epoch {self.current_epoch} skipped {skipped} of {self._epoch_batches} optimiser steps ({reasons})")

    def validation_step(self, batch: TensorDictBase, batch_idx: int) -> None:
        out = self(batch)
        self.log("val/loss", self.loss(out), prog_bar=True, batch_size=batch.batch_size[0], sync_dist=True)
        self.val_metrics.update(out)

    def on_validation_epoch_end(self) -> None:
        for name, value in self.val_metrics.compute().items():
            self.log(f"val/{name}", value, sync_dist=False)
        self.val_metrics.reset()

    def test_step(self, batch: TensorDictBase, batch_idx: int, dataloader_idx: int = 0) -> None:
        self.test_metrics[dataloader_idx].update(self(batch))

    def on_test_epoch_end(self) -> None:
        self.test_results = {}
        for name, metric in zip(self.test_names, self.test_metrics):
            result = metric.compute()
            self.test_results[name] = result
            for key, value in result.items():
                self.log(f"test/{name}/{key}", value, add_dataloader_idx=False)
        self.print(results_table(self.test_results))

    def predict_step(self, batch: TensorDictBase, batch_idx: int, dataloader_idx: int = 0) -> TensorDictBase:
        out = rollout(self.estimator, batch)
        return out.update(batch.select("meta", keys.STEP_MASK, strict=False)).cpu()
