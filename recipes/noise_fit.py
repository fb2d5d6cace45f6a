"""The measurement noise a measurement model leaves unexplained, fitted on the training split.

The converter's ``R`` of a fused point counts the contour offset (where on the object the
detections lie) as white noise. A model that predicts that offset (``VisibleFace``) leaves only
its spread, so its filter would be underconfident with the converter's ``R``. The position
block of ``R`` is rescaled by one number fitted on the training split against the true state
(so never on a split the study reports): the scale ``s`` that gives the fused point's position
residual against the model, ``r = z̄ − h(x)``, a mean squared Mahalanobis distance of 2 (its
dof) under ``s R̄``.

Example:
    >>> import torch
    >>> from estimators import PositionVelocity, keys
    >>> from estimators.testing import random_sequence
    >>> seq = random_sequence(batch=64, steps=20, n_points=1, dtype=torch.float64)
    >>> 0.8 < position_noise_scale([seq], PositionVelocity()) < 1.2   # correctly specified: about 1
    True
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from tensordict import TensorDictBase

from estimators import keys
from estimators.equations import fused_measurement

POSITION_DOF = 2


def known_truth(batch: TensorDictBase, components: int) -> torch.Tensor:
    """The real steps (``step_mask``, where the batch has one) whose first ``components`` true
    state components are known: ``[*B, T]`` bool."""
    known = batch.get(keys.TARGET_MASK)[..., :components].all(-1)
    return known & batch.get(keys.STEP_MASK) if keys.STEP_MASK in batch.keys() else known


def position_noise_scale(batches: Iterable[TensorDictBase], model) -> float:
    """``s`` with ``mean(rᵀ (s R̄)⁻¹ r) = 2`` over every step with a point and a known true
    position, ``r`` the fused point's position residual against ``model.h`` of the truth."""
    total, count = 0.0, 0
    for batch in batches:
        z, R, mask = batch.get(keys.MEASUREMENT_Z), batch.get(keys.MEASUREMENT_R), batch.get(keys.MEASUREMENT_MASK)
        fused_z, fused_R, any_point = fused_measurement(z.double(), R.double(), mask)
        truth = batch.get(keys.TARGET_STATE).double()
        known = any_point & known_truth(batch, 2)
        context = {key: batch.get(key)[..., 0, :].double() for key in model.context_keys}  # a step is one scan
        residual = (fused_z - model.h(truth, context))[..., :2][known]
        position_R = fused_R[..., :2, :2][known]
        total += float((residual[..., None, :] @ torch.linalg.solve(position_R, residual[..., None])).sum())
        count += int(known.sum())
    if count == 0:
        raise ValueError("position_noise_scale: no step with a point and a known true position to fit the noise on")
    scale = total / (POSITION_DOF * count)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"position_noise_scale: the fitted scale is {scale!r}, expected a positive number")
    return scale


def scale_position_noise(batch: TensorDictBase, scale: float) -> TensorDictBase:
    """``batch`` with every point's ``R`` rescaled ``D R D``, ``D = diag(√s, √s, 1, …)``: the
    position block by ``s``, its cross terms by ``√s`` (positive definite as before)."""
    R = batch.get(keys.MEASUREMENT_R)
    d = torch.ones(R.shape[-1], dtype=R.dtype, device=R.device)
    d[:POSITION_DOF] = math.sqrt(scale)
    return batch.clone(False).set(keys.MEASUREMENT_R, R * d[:, None] * d[None, :])
