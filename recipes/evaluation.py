"""Evaluating the study's estimators: the metrics of a rollout over batches, over several
evaluation sets at once, the calibration control's batches, and the mean over seeds.

Example:
    >>> from recipes.evaluation import combine_seeds
    >>> combine_seeds([{"IMM": {"test": {"nees": 4.0}}}, {"IMM": {"test": {"nees": 5.0}}}])["IMM"]["test"]["nees"]
    4.5
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from datamodules.clusters import joined_continuous_tracks
from estimators import PositionVelocity, keys
from estimators.metrics import EstimationMetrics
from estimators.rollout import rollout
from recipes.task import TARGET_KEYS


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

    metric, parts = EstimationMetrics.for_estimator(estimator, keep_traces=keep_traces), []
    for batch in batches:
        out = rollout(estimator, batch).update(batch.select(*TARGET_KEYS, "meta", strict=False))
        metric.update(out)
        if keep_traces:
            parts.append(step_arrays(out))
    return metric.compute(), (scene_traces(parts, metric) if keep_traces else None)


@dataclass
class EvaluationSet:
    """One evaluation split of one seed: its K-step windows (``windows()`` yields their
    batches) or a drive's continuous tracks (``continuous``: the ``(root, split)`` of
    :func:`~datamodules.clusters.continuous_tracks`)."""

    windows: Callable[[], Iterable[TensorDictBase]] | None = None
    continuous: tuple[str, str] | None = None
    transform: Callable[[TensorDictBase], TensorDictBase] | None = None  # applied to the continuous tracks


@torch.no_grad()
def evaluate_sets(estimator: torch.nn.Module, sets: list[tuple[Hashable, EvaluationSet]], measurement: str = "cartesian",
                  dtype: torch.dtype = torch.float32, keep_traces: Iterable[Hashable] = (),
                  windows_per_rollout: int = 512) -> dict[Hashable, tuple[dict, dict | None]]:
    """The metrics of ``estimator`` on each of ``sets`` (by its key), and for the keys in
    ``keep_traces`` the per-step arrays of the figures (else None).

    The sets share rollouts: every continuous track of every set is rolled out in one
    ``[tracks, T_max]`` batch, and the windows of all sets in batches of up to
    ``windows_per_rollout`` windows; each set's metrics count its own rows only. A row's
    outputs do not depend on the other rows of its batch (but for float rounding: a seed's
    smoke study alone and beside another differ in 1 of 2926 four-digit numbers, by one in the
    last digit), so this gives each set's metrics while an estimator whose cost is per step
    (the torch step, which the filters on raw detections run) pays for far fewer steps.
    """
    from recipes.report import scene_traces, step_arrays

    keep = set(keep_traces)
    metrics = {key: EstimationMetrics.for_estimator(estimator, keep_traces=key in keep) for key, _ in sets}
    parts: dict[Hashable, list] = {key: [] for key, _ in sets if key in keep}

    def roll(batch: TensorDictBase, owners: list[tuple[Hashable, object]]) -> None:
        out = rollout(estimator, batch).update(batch.select(*TARGET_KEYS, "meta", strict=False))
        for key, rows in owners:
            part = out[rows]
            metrics[key].update(part)
            if key in parts:
                parts[key].append(step_arrays(part))

    drives = [(key, s.continuous) for key, s in sets if s.continuous is not None]
    if drives:
        tracks, source = joined_continuous_tracks([d for _, d in drives], dtype, measurement=measurement)
        transforms = {id(s.transform): s.transform for _, s in sets if s.continuous is not None}
        if len(transforms) > 1:
            raise ValueError("evaluate_sets: the continuous tracks of one call share one transform")
        transform = next(iter(transforms.values()))
        tracks = transform(tracks) if transform is not None else tracks
        roll(tracks, [(key, torch.from_numpy(np.flatnonzero(source == i))) for i, (key, _) in enumerate(drives)])
    pending, owners, count = [], [], 0
    for key, s in sets:
        if s.windows is None:
            continue
        for batch in s.windows():
            pending.append(batch)
            owners.append((key, slice(count, count + batch.shape[0])))
            count += batch.shape[0]
            if count >= windows_per_rollout:
                roll(torch.cat(pending, 0) if len(pending) > 1 else pending[0], owners)
                pending, owners, count = [], [], 0
    if pending:
        roll(torch.cat(pending, 0) if len(pending) > 1 else pending[0], owners)
    return {key: (metrics[key].compute(), scene_traces(parts[key], metrics[key]) if key in parts and parts[key] else None)
            for key, _ in sets}


def mean_over_seeds(values: list):
    """The mean of one number's per-seed values, to the report's four digits; None where a
    seed lacks it (a mean over some of the seeds would not be the mean over seeds). It is
    computed from the rounded per-seed values that metrics.json holds beside it.

    Example:
        >>> mean_over_seeds([1.0, 2.0, 4.0]), mean_over_seeds([1.0, None])
        (2.333, None)
    """
    if not values or any(v is None for v in values):
        return None
    return rounded(float(sum(values)) / len(values))


def combine_seeds(runs: list[dict]) -> dict:
    """Each seed's ``results[estimator][split][metric]`` (rounded) -> their mean over seeds
    (:func:`mean_over_seeds`), with ``<metric>_per_seed`` (the seeds' values in seed order,
    None where a seed lacks it) beside each metric.

    Example:
        >>> combine_seeds([{"IMM": {"test": {"position_rmse": 1.0}}}, {"IMM": {"test": {"position_rmse": 2.0}}}])
        {'IMM': {'test': {'position_rmse': 1.5, 'position_rmse_per_seed': [1.0, 2.0]}}}
    """
    combined = {}
    for name in dict.fromkeys(n for run in runs for n in run):
        combined[name] = {}
        for split in dict.fromkeys(s for run in runs for s in run.get(name, {})):
            entry = {}
            for metric in dict.fromkeys(m for run in runs for m in run.get(name, {}).get(split, {})):
                values = [run.get(name, {}).get(split, {}).get(metric) for run in runs]
                entry[metric] = mean_over_seeds(values)
                entry[f"{metric}_per_seed"] = values
            combined[name][split] = entry
    return combined


def rounded(value):
    """Four significant digits: the report prints exactly these numbers."""
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [rounded(v) for v in value]
    if isinstance(value, float):
        return float(f"{value:.4g}") if value == value else None
    return value
