"""Fixed-interval smoothing of a rollout: Rauch-Tung-Striebel for a Kalman filter, a
two-pass smoother for an IMM.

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
EKF and UKF included), so this is exact for all of them.

The IMM's (:func:`imm_smooth`) runs in two passes. First the mode probabilities, backwards
along the Markov chain of modes from the filter's (the mode half of Kim's smoother, Kim 1994,
J. Econometrics 60): ``μ_{t|T}(j) = μ_t(j) Σ_k p_jk μ_{t+1|T}(k) / c̄_{t+1}(k)`` with
``c̄_{t+1}(k) = Σ_j p_jk μ_t(j)``. Then one Gaussian filter over the measurements again, whose
motion from ``t`` to ``t+1`` is the moment-matched mixture of the modes' under
``μ_{t+1|T}``: prior mean ``F̄ x``, ``F̄ = Σ μ(k) F_k``, covariance ``Σ μ(k) (F_k P F_kᵀ + Q_k +
(F_k x − F̄ x)(…)ᵀ)``, cross-covariance ``P F̄ᵀ``, and the IMM's own measurement update; its
RTS pass with those priors gives the states. Kim's state half (an RTS step per pair of modes,
collapsed at every step) was measured and not kept: with little process noise its collapse
errors add up backwards, and on tracks switching between straight and turning motion it
smoothed up to 28 times worse than it filtered over 80-200 steps, where this form's squared
error was 0.42 of the filter's or less; on 10 steps this form lies 0.04 (RMS over position
and velocity) from the exact smoother (every sequence of modes enumerated), the filter 0.34
(tests/estimators/test_smoothing.py). For one mode, or identical modes, it is the RTS smoother.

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
from estimators.equations import combine, sequential_updates, symmetrise


def _rts_step(x: Tensor, P: Tensor, prior_x: Tensor, prior_P: Tensor, F: Tensor, next_x: Tensor,
              next_P: Tensor) -> tuple[Tensor, Tensor]:
    """One backward step: ``C = P Fᵀ (P⁻)⁻¹``, ``x + C (x̂ₙ − x⁻)``, ``P + C (P̂ₙ − P⁻) Cᵀ``."""
    # Cᵀ = (P⁻)⁻¹ F P: a solve, no inverse (P⁻ symmetric positive definite).
    gain = torch.linalg.solve(prior_P, F @ P).mT
    return (x + (gain @ (next_x - prior_x).unsqueeze(-1)).squeeze(-1),
            symmetrise(P + gain @ (next_P - prior_P) @ gain.mT))


def _backward(x: Tensor, P: Tensor, prior_x: Tensor, prior_P: Tensor, F: Tensor, starts: Tensor) -> tuple[Tensor, Tensor]:
    """The RTS recursion over ``[*B, T, ...]`` posteriors, the next steps' priors and the
    transitions into them, never across a restart (``starts [*B, T]``)."""
    smoothed_x, smoothed_P = [x[..., -1, :]], [P[..., -1, :, :]]
    for t in range(x.shape[-2] - 2, -1, -1):
        step_x, step_P = _rts_step(x[..., t, :], P[..., t, :, :], prior_x[..., t + 1, :], prior_P[..., t + 1, :, :],
                                   F[..., t + 1, :, :], smoothed_x[-1], smoothed_P[-1])
        restart = starts[..., t + 1]
        smoothed_x.append(torch.where(restart[..., None], x[..., t, :], step_x))
        smoothed_P.append(torch.where(restart[..., None, None], P[..., t, :, :], step_P))
    return torch.stack(smoothed_x[::-1], -2), torch.stack(smoothed_P[::-1], -3)


def rts_smooth(motion, outputs: TensorDictBase, sequence: TensorDictBase) -> tuple[Tensor, Tensor]:
    """The smoothed states ``[*B, T, 6]`` and covariances ``[*B, T, 6, 6]`` of a Kalman filter
    with ``motion`` from its rollout ``outputs`` (prior and posterior of every step) over
    ``sequence`` (its ``dt`` and ``is_init``)."""
    x, P = outputs.get(keys.POSTERIOR_STATE), outputs.get(keys.POSTERIOR_COVARIANCE)
    dt, starts = sequence.get(keys.DT).to(x.dtype), sequence.get(keys.IS_INIT)[..., 0]
    return _backward(x, P, outputs.get(keys.PRIOR_STATE), outputs.get(keys.PRIOR_COVARIANCE),
                     motion.transition(dt).to(x.dtype), starts)


def smoothed_mode_probabilities(transition: Tensor, probabilities: Tensor, starts: Tensor) -> Tensor:
    """``μ_{t|T} [*B, T, r]`` from the filter's ``μ_t`` and ``transition`` (``p_jk``), backwards
    along the chain of modes, never across a restart (module docstring)."""
    tiny = torch.finfo(probabilities.dtype).tiny
    smoothed = [probabilities[..., -1, :]]
    for t in range(probabilities.shape[-2] - 2, -1, -1):
        now = probabilities[..., t, :]
        ratio = smoothed[-1] / (now @ transition).clamp_min(tiny)  # μ_{t+1|T}(k) / c̄_{t+1}(k)
        step = now * (transition * ratio.unsqueeze(-2)).sum(-1)
        smoothed.append(torch.where(starts[..., t + 1, None], now, step))
    return torch.stack(smoothed[::-1], -2)


def imm_smooth(imm, outputs: TensorDictBase, sequence: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
    """The IMM's two-pass smoother (module docstring) from its rollout ``outputs`` (its
    posteriors and mode probabilities) over ``sequence`` (the measurements again): the
    smoothed states ``[*B, T, 6]``, covariances ``[*B, T, 6, 6]`` and mode probabilities
    ``[*B, T, r]``. The second pass starts each track from the IMM's posterior at its start;
    its own posteriors (the last step's is the smoothed one) are the moment-matched model's,
    not the IMM's."""
    posterior_x, posterior_P = outputs.get(keys.POSTERIOR_STATE), outputs.get(keys.POSTERIOR_COVARIANCE)
    dtype = posterior_x.dtype
    dt, starts = sequence.get(keys.DT).to(dtype), sequence.get(keys.IS_INIT)[..., 0]
    z, R, mask = (sequence.get(k) for k in (keys.MEASUREMENT_Z, keys.MEASUREMENT_R, keys.MEASUREMENT_MASK))
    context = {k: sequence.get(k) for k in imm.measurement.context_keys}
    modes = smoothed_mode_probabilities(imm.transition_matrix.to(dtype), outputs.get(keys.IMM_PROBABILITIES), starts)
    F_modes = torch.stack([m.transition(dt) for m in imm.models], -3).to(dtype)  # [*B, T, r, 6, 6]
    Q_modes = torch.stack([m.process_noise(dt) for m in imm.models], -3).to(dtype)
    F = (modes[..., None, None] * F_modes).sum(-3)  # F̄ [*B, T, 6, 6]
    x, P = posterior_x[..., 0, :], posterior_P[..., 0, :, :]
    xs, Ps, prior_xs, prior_Ps = [x], [P], [x], [P]
    for t in range(1, dt.shape[-1]):
        prior_x, prior_P = combine(modes[..., t, :], (F_modes[..., t, :, :, :] @ x[..., None, :, None]).squeeze(-1),
                                   F_modes[..., t, :, :, :] @ P.unsqueeze(-3) @ F_modes[..., t, :, :, :].mT + Q_modes[..., t, :, :, :])
        x, P, _ = sequential_updates(prior_x, prior_P, z[..., t, :, :], R[..., t, :, :, :], mask[..., t, :],
                                     imm.measurement, {k: v[..., t, :, :] for k, v in context.items()}, imm.sigma_points)
        restart = starts[..., t]
        x = torch.where(restart[..., None], posterior_x[..., t, :], x)
        P = torch.where(restart[..., None, None], posterior_P[..., t, :, :], P)
        xs.append(x), Ps.append(P), prior_xs.append(prior_x), prior_Ps.append(prior_P)
    state, covariance = _backward(torch.stack(xs, -2), torch.stack(Ps, -3), torch.stack(prior_xs, -2),
                                  torch.stack(prior_Ps, -3), F, starts)
    return state, covariance, modes
