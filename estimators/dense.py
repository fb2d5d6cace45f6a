"""Whole sequences of the Kalman filter and the IMM in dense batched tensors: the fast
differentiable path.

The reference step (:mod:`estimators.kalman`, :mod:`estimators.imm`) works on unrolled
entries: exact and cheap per element, but a 6x6 product is dozens of tiny tensors, so autograd
records thousands of nodes per step and training is bound by per-operation overhead. Here the
same equations run on ``[N, r, 6, 6]`` tensors (batched matmul, Cholesky, triangular solves),
about 200 operations a step whatever the batch, with ``F(dt)`` and ``Q(dt)`` of every step built
once per sequence. The results equal the reference step's up to rounding (tested on every
output and gradient); the estimators take this path where gradients are needed and the fused
native kernel does not apply.

Shapes: ``z [N, T, P, 4]``, ``R [N, T, P, 4, 4]``, ``mask [N, T, P]``, ``dt`` and ``is_init``
``[N, T]``; a model axis ``r`` sits after ``N`` inside the recurrence.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from estimators import keys
from estimators.linalg import Unfactorable
from estimators.kalman import initial_estimate

N_OBS = keys.MEASUREMENT_DIM
LOG_2PI = math.log(2 * math.pi)


def update(x: Tensor, P: Tensor, z: Tensor, R: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One Joseph-form update with ``H = [I₄ 0]`` where ``valid``: ``x [..., 6]``, ``P [..., 6, 6]``,
    ``z [..., 4]``, ``R [..., 4, 4]``, ``valid [...]``.

    Returns the new ``x``, ``P``, the residual ``ν``, ``S`` and ``log N(ν; 0, S)`` (0 where not valid).
    """
    eye4 = torch.eye(N_OBS, dtype=P.dtype, device=P.device)
    R = torch.where(valid[..., None, None], R, eye4)  # padding may hold any R
    S = P[..., :N_OBS, :N_OBS] + R
    cholesky, info = torch.linalg.cholesky_ex(S)
    if bool((info != 0).any()):
        raise Unfactorable("innovation covariance not positive definite")
    gain = torch.cholesky_solve(P[..., :N_OBS, :], cholesky).mT  # K = P Hᵀ S⁻¹
    residual = z - x[..., :N_OBS]
    new_x = x + (gain @ residual.unsqueeze(-1)).squeeze(-1)
    identity_minus_kh = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device).expand_as(P).clone()
    identity_minus_kh[..., :, :N_OBS] -= gain
    new_P = identity_minus_kh @ P @ identity_minus_kh.mT + gain @ R @ gain.mT
    new_P = 0.5 * (new_P + new_P.mT)
    whitened = torch.linalg.solve_triangular(cholesky, residual.unsqueeze(-1), upper=False).squeeze(-1)
    log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
    log_likelihood = -0.5 * (whitened.square().sum(-1) + log_det + N_OBS * LOG_2PI)
    v = valid[..., None]
    return (torch.where(v, new_x, x), torch.where(v[..., None], new_P, P), torch.where(v, residual, 0.0), S,
            torch.where(valid, log_likelihood, 0.0))


def combine(weights: Tensor, means: Tensor, covariances: Tensor) -> tuple[Tensor, Tensor]:
    """Moment matching over the model axis: ``weights [N, r]``, ``means [N, r, d]``, ``covariances
    [N, r, d, d]`` -> ``[N, d]``, ``[N, d, d]``."""
    mean = (weights.unsqueeze(-1) * means).sum(-2)
    spread = means - mean.unsqueeze(-2)
    cov = (weights[..., None, None] * (covariances + spread.unsqueeze(-1) * spread.unsqueeze(-2))).sum(-3)
    return mean, 0.5 * (cov + cov.mT)


def mix(probabilities: Tensor, states: Tensor, covariances: Tensor, transition_matrix: Tensor):
    """The IMM's interaction over ``[*B, r, ...]``: ``c̄ = μ p``, the mixing probabilities ``μ_{i|j}``,
    and the mixed states ``[*B, r, d]`` and covariances ``[*B, r, d, d]`` each model starts from."""
    c_bar = probabilities @ transition_matrix  # c̄_j = Σ_i μ_i p_ij
    tiny = torch.finfo(probabilities.dtype).tiny
    mixing = transition_matrix * probabilities.unsqueeze(-1) / c_bar.clamp_min(tiny).unsqueeze(-2)  # μ_{i|j}
    mixed_states = torch.einsum("...ij,...id->...jd", mixing, states)
    spread = states.unsqueeze(-2) - mixed_states.unsqueeze(-3)  # [*B, i, j, d]
    outer = covariances.unsqueeze(-3) + spread.unsqueeze(-1) * spread.unsqueeze(-2)
    return c_bar, mixed_states, torch.einsum("...ij,...ijde->...jde", mixing, outer)


def predict(states: Tensor, covariances: Tensor, transition: Tensor, process_noise: Tensor) -> tuple[Tensor, Tensor]:
    """``F x`` and ``F P Fᵀ + Q`` (symmetrised), batched over any leading dims."""
    predicted_cov = transition @ covariances @ transition.mT + process_noise
    return (transition @ states.unsqueeze(-1)).squeeze(-1), 0.5 * (predicted_cov + predicted_cov.mT)


def run_imm(models, transition_matrix: Tensor | None, initial_probabilities: Tensor | None, z: Tensor, R: Tensor,
            mask: Tensor, dt: Tensor, is_init: Tensor, initial_acceleration_variance: float,
            carry: dict | None = None) -> dict[str, Tensor]:
    """The IMM (or, with one model and no transition matrix, the Kalman filter) over whole sequences.

    Args:
        models: the motion models.
        transition_matrix: ``[r, r]`` Markov matrix (None for a single Kalman filter).
        initial_probabilities: ``[r]`` mode probabilities at a track's start.
        carry: the previous step's ``IMM_*`` (or posterior) state keys, ``[N, ...]``, or None.

    Returns:
        The schema's outputs stacked over time, ``[N, T, ...]``, keyed like the reference step's.
    """
    n, steps, n_points = z.shape[0], z.shape[1], z.shape[2]
    r, dtype = len(models), z.dtype
    init_state, init_cov, used = initial_estimate(z, R, mask, initial_acceleration_variance)
    updates = mask & ~(used & is_init[..., None])
    safe_dt = torch.where(is_init, torch.ones_like(dt), dt)
    transition = torch.stack([m.transition(safe_dt) for m in models], 2)  # [N, T, r, 6, 6], built once
    process_noise = torch.stack([m.process_noise(safe_dt) for m in models], 2)
    single = transition_matrix is None
    if not single:
        transition_matrix = transition_matrix.to(dtype)
        init_probs = initial_probabilities.to(dtype).expand(n, r)
    else:
        init_probs = torch.ones(n, 1, dtype=dtype, device=z.device)
    if carry:
        if single:
            probs, states, covs = init_probs, carry[keys.POSTERIOR_STATE][:, None], carry[keys.POSTERIOR_COVARIANCE][:, None]
        else:
            probs, states, covs = carry[keys.IMM_PROBABILITIES], carry[keys.IMM_STATE], carry[keys.IMM_COVARIANCE]
    else:
        probs = states = covs = None
    tiny = torch.finfo(dtype).tiny
    out = {k: [] for k in ("prior_state", "prior_cov", "state", "cov", "residual", "innovation_cov", "log_likelihood",
                           "c_bar", "probs", "states", "covs")}
    for t in range(steps):
        start = init_state[:, t, None].expand(n, r, 6), init_cov[:, t, None].expand(n, r, 6, 6)
        if states is None:
            c_bar, states, covs = init_probs, *start
        else:
            if single:
                c_bar, mixed_states, mixed_covs = probs, states, covs
            else:
                c_bar, mixed_states, mixed_covs = mix(probs, states, covs, transition_matrix)
            predicted, predicted_cov = predict(mixed_states, mixed_covs, transition[:, t], process_noise[:, t])
            restart = is_init[:, t]
            c_bar = torch.where(restart[:, None], init_probs, c_bar)
            states = torch.where(restart[:, None, None], start[0], predicted)
            covs = torch.where(restart[:, None, None, None], start[1], predicted_cov)
        prior_state, prior_cov = combine(c_bar, states, covs)
        log_weights = c_bar.clamp_min(tiny).log()
        residuals, innovation_covs, log_likelihoods = [], [], []
        for point in range(n_points):
            valid = updates[:, t, point]
            before = states
            states, covs, _, S, model_log_likelihood = update(
                states, covs, z[:, t, None, point], R[:, t, None, point], valid[:, None].expand(n, r))
            # The mixture's predictive moments for this point, for NIS and its likelihood.
            predicted_z, innovation_cov = combine(log_weights.exp(), before[..., :N_OBS], S)
            residuals.append(torch.where(valid[:, None], z[:, t, point] - predicted_z, 0.0))
            innovation_covs.append(innovation_cov)
            joint = log_weights + model_log_likelihood
            log_likelihoods.append(torch.where(valid, torch.logsumexp(joint, -1), 0.0))
            log_weights = torch.where(valid[:, None], torch.log_softmax(joint, -1), log_weights)
        probs = log_weights.exp()
        state, cov = combine(probs, states, covs)
        for key, value in (("prior_state", prior_state), ("prior_cov", prior_cov), ("state", state), ("cov", cov),
                           ("residual", torch.stack(residuals, 1)), ("innovation_cov", torch.stack(innovation_covs, 1)),
                           ("log_likelihood", torch.stack(log_likelihoods, 1)), ("c_bar", c_bar), ("probs", probs),
                           ("states", states), ("covs", covs)):
            out[key].append(value)
    stacked = {k: torch.stack(v, 1) for k, v in out.items()}
    result = {
        keys.PRIOR_STATE: stacked["prior_state"], keys.PRIOR_COVARIANCE: stacked["prior_cov"],
        keys.POSTERIOR_STATE: stacked["state"], keys.POSTERIOR_COVARIANCE: stacked["cov"],
        keys.POSTERIOR_COVARIANCE_KNOWN: torch.ones_like(stacked["cov"], dtype=torch.bool),
        keys.INNOVATION_RESIDUAL: stacked["residual"], keys.INNOVATION_COVARIANCE: stacked["innovation_cov"],
        keys.INNOVATION_LOG_LIKELIHOOD: stacked["log_likelihood"], keys.INNOVATION_MASK: updates,
    }
    if not single:
        result.update({keys.IMM_PRIOR_PROBABILITIES: stacked["c_bar"], keys.IMM_PROBABILITIES: stacked["probs"],
                       keys.IMM_STATE: stacked["states"], keys.IMM_COVARIANCE: stacked["covs"]})
    return result
