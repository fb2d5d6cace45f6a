"""A track's start from its first real point: the initial estimate every filter shares.

The reference steps (:mod:`estimators.kalman`, :mod:`estimators.imm`, :mod:`estimators.kalmannet`)
and the whole-sequence paths (:mod:`estimators.dense`, :mod:`estimators.scan`) all start a
track here, so none of them imports another for it (:func:`initial_estimate` is also
importable from :mod:`estimators.kalman`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from estimators import keys
from estimators import linalg as la
from estimators.measurements import MeasurementModel

N_OBS = keys.MEASUREMENT_DIM


def initial_estimate(z: Tensor, R: Tensor, mask: Tensor, acceleration_variance: Tensor,
                     measurement: MeasurementModel | None = None, context: dict | None = None
                     ) -> tuple[Tensor, Tensor, Tensor]:
    """Start a track from its first real point: ``x = (z, 0, 0)``, ``P = diag(R, σ_a² I₂)``.

    The remaining points of the step are then sequential updates, which gives the exact
    posterior under a flat prior on position and velocity. With another ``measurement``
    model, position and velocity come from its :meth:`~estimators.measurements.MeasurementModel.initial_state`
    of the first point (``context``: its per-point entries ``[*B, P, k]``).

    Returns:
        ``state [*B, 6]``, ``covariance [*B, 6, 6]`` and ``used [*B, P]``, true at the point
        consumed by the initialisation.
    """
    context = context or {}
    if mask.shape[-1] == 1:  # the first point is the only one: no gather needed
        used, z0, R0 = mask, z[..., 0, :], R[..., 0, :, :]
        context0 = {k: v[..., 0, :] for k, v in context.items()}
    else:
        first = mask.to(torch.int8).argmax(-1)  # index of the first real point
        used = torch.nn.functional.one_hot(first, mask.shape[-1]).bool() & mask
        z0, R0 = la.select(z, first), la.select(R, first)
        context0 = {k: la.select(v, first) for k, v in context.items()}
    if measurement is not None:
        z0, R0 = measurement.initial_state(z0, R0, context0)
    batch = z.shape[:-2]
    state = torch.cat([z0, z0.new_zeros(*batch, 2)], dim=-1)
    covariance = z.new_zeros(*batch, 6, 6)
    covariance[..., :N_OBS, :N_OBS] = R0
    covariance[..., 4, 4] = acceleration_variance
    covariance[..., 5, 5] = acceleration_variance
    return state, covariance, used
