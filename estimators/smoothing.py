"""Fixed-interval Rauch-Tung-Striebel smoothing of a Kalman filter's rollout.

Backwards from the last step, with the filter's posterior ``x_t, P_t``, the next step's
prior ``x⁻_{t+1}, P⁻_{t+1}`` and its transition ``F_{t+1} = F(dt_{t+1})`` (Rauch, Tung &
Striebel 1965; Bar-Shalom, Li & Kirubarajan 2001, §8.6):

    ``C_t = P_t F_{t+1}ᵀ (P⁻_{t+1})⁻¹``
    ``x̂_t = x_t + C_t (x̂_{t+1} − x⁻_{t+1})``
    ``P̂_t = P_t + C_t (P̂_{t+1} − P⁻_{t+1}) C_tᵀ``

The last step's smoothed estimate is its posterior, and so is the last step of a track that
the next step restarts (``is_init``): the recursion never crosses a track's start. The priors
are the rollout's own, so a known input (the oracle's) or a dt = 0 padding step is smoothed
as it was filtered. A Kalman filter's motion is linear for every measurement model (its
EKF and UKF included), so this is exact for all of them; the IMM's mixture is not (no IMM
smoother yet).

Example:
    >>> import torch
    >>> from estimators import KalmanFilter, rollout
    >>> from estimators.testing import random_sequence
    >>> out = rollout(KalmanFilter(), random_sequence(batch=2, steps=20, n_points=1, dtype=torch.float64), smooth=True)
    >>> smoothed = out["smoothed", "covariance"].diagonal(dim1=-2, dim2=-1)[:, :-1, 0]
    >>> filtered = out["posterior", "covariance"].diagonal(dim1=-2, dim2=-1)[:, :-1, 0]
    >>> bool((smoothed <= filtered + 1e-12).all())       # the future only adds information
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from estimators import keys
from estimators.equations import symmetrise


def rts_smooth(motion, outputs: TensorDictBase, sequence: TensorDictBase) -> tuple[Tensor, Tensor]:
    """The smoothed states ``[*B, T, 6]`` and covariances ``[*B, T, 6, 6]`` of a Kalman filter
    with ``motion`` from its rollout ``outputs`` (prior and posterior of every step) over
    ``sequence`` (its ``dt`` and ``is_init``)."""
    x, P = outputs.get(keys.POSTERIOR_STATE), outputs.get(keys.POSTERIOR_COVARIANCE)
    prior_x, prior_P = outputs.get(keys.PRIOR_STATE), outputs.get(keys.PRIOR_COVARIANCE)
    dt, starts = sequence.get(keys.DT).to(x.dtype), sequence.get(keys.IS_INIT)[..., 0]
    smoothed_x, smoothed_P = [x[..., -1, :]], [P[..., -1, :, :]]
    for t in range(x.shape[-2] - 2, -1, -1):
        F = motion.transition(dt[..., t + 1]).to(x.dtype)
        # C_tᵀ = (P⁻_{t+1})⁻¹ F P_t: a solve, no inverse (P⁻ symmetric positive definite).
        gain = torch.linalg.solve(prior_P[..., t + 1, :, :], F @ P[..., t, :, :]).mT
        next_x, next_P = smoothed_x[-1], smoothed_P[-1]
        step_x = x[..., t, :] + (gain @ (next_x - prior_x[..., t + 1, :]).unsqueeze(-1)).squeeze(-1)
        step_P = symmetrise(P[..., t, :, :] + gain @ (next_P - prior_P[..., t + 1, :, :]) @ gain.mT)
        restart = starts[..., t + 1]
        smoothed_x.append(torch.where(restart[..., None], x[..., t, :], step_x))
        smoothed_P.append(torch.where(restart[..., None, None], P[..., t, :, :], step_P))
    return torch.stack(smoothed_x[::-1], -2), torch.stack(smoothed_P[::-1], -3)
