"""Whole sequences of the IMM (and of a Kalman filter, as its one-mode case): the filters' fast
differentiable path, and the dense algebra it shares with :mod:`estimators.scan`.

The reference step (:mod:`estimators.kalman`, :mod:`estimators.imm`) works on unrolled
entries: exact and cheap per element, but a 6x6 product is dozens of tiny tensors, so autograd
records thousands of nodes per step and training is bound by per-operation overhead. Here
each step updates once, with its points fused, ``F(dt)`` and ``Q(dt)`` of every step built once
per sequence, and the recursion runs either on the CPU operator of
:mod:`estimators.native_recursion` (float64, its adjoint written by hand: what the estimators
take on the CPU) or in torch on ``[N, r, 6, 6]`` tensors (batched matmul, Cholesky, triangular
solves; about 200 operations a step whatever the batch: CUDA, no compiler, ``native=False``;
the Kalman filter takes the scan there). The results equal the reference step's up to
rounding (tested on every output and gradient).

Shapes: ``z [N, T, P, 4]``, ``R [N, T, P, 4, 4]``, ``mask [N, T, P]``, ``dt`` and ``is_init``
``[N, T]``; a model axis ``r`` sits after ``N`` inside the recurrence.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from estimators import backends, keys, native_recursion
from estimators.initial import initial_estimate
from estimators.linalg import Unfactorable, fused_measurement
from estimators.native import all_known

N_OBS = keys.MEASUREMENT_DIM
LOG_2PI = math.log(2 * math.pi)


def update(x: Tensor, P: Tensor, z: Tensor, R: Tensor, valid: Tensor | None = None
           ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One update with ``H = [I₄ 0]`` where ``valid`` (None: everywhere): ``x [..., 6]``,
    ``P [..., 6, 6]``, ``z [..., 4]``, ``R [..., 4, 4]``, ``valid [...]``.

    One triangular solve ``L⁻¹ [H P | ν]`` (``S = L Lᵀ``) gives ``U = L⁻¹ H P`` and the whitened
    residual ``w = L⁻¹ ν``: ``x + Uᵀ w``, ``P − Uᵀ U`` (symmetric by construction) and
    ``log N(ν; 0, S)`` from ``|w|²`` and ``L``'s diagonal. The reference step's Joseph form gives
    the same in exact arithmetic; this is a third of the operations, which is what a
    differentiable recursion on small tensors pays for.

    Returns the new ``x``, ``P``, the residual ``ν``, ``S``, ``log N(ν; 0, S)`` (0 where not valid)
    and whether any ``S`` failed to factor (a tensor: the caller checks once, not every step).
    """
    if valid is not None:
        R = torch.where(valid[..., None, None], R, torch.eye(N_OBS, dtype=P.dtype, device=P.device))  # padding: any R
    S = P[..., :N_OBS, :N_OBS] + R
    cholesky, info = torch.linalg.cholesky_ex(S)
    residual = z - x[..., :N_OBS]
    solved = torch.linalg.solve_triangular(cholesky, torch.cat([P[..., :N_OBS, :], residual.unsqueeze(-1)], -1), upper=False)
    factor, whitened = solved[..., :-1], solved[..., -1]
    new_x = x + (factor.mT @ whitened.unsqueeze(-1)).squeeze(-1)
    new_P = P - factor.mT @ factor
    log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
    log_likelihood = -0.5 * (whitened.square().sum(-1) + log_det + N_OBS * LOG_2PI)
    failed = (info != 0).any()
    if valid is None:
        return new_x, new_P, residual, S, log_likelihood, failed
    v = valid[..., None]
    return (torch.where(v, new_x, x), torch.where(v[..., None], new_P, P), torch.where(v, residual, 0.0), S,
            torch.where(valid, log_likelihood, 0.0), failed)


def combine(weights: Tensor, means: Tensor, covariances: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """Moment matching over the model axis: ``weights [N, r]``, ``means [N, r, d]``, ``covariances
    [N, r, d, d]`` -> ``[N, d]``, ``[N, d, d]`` (None without ``covariances``: the mean alone)."""
    mean = (weights.unsqueeze(-1) * means).sum(-2)
    if covariances is None:
        return mean, None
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


def widened(*values):
    """Each floating tensor (or dict of them) in float64, others as they are.

    The whole-sequence paths reassociate the reference step's algebra (a scan's products over
    many steps; each step's points fused by inverting their R), and on real clusters, whose
    Doppler-only velocity makes R nearly singular (cond ~1e4), that loses far more in float32
    than the sequential step does: on the default study's validation windows, in float32, the
    scan missed the float64 filter by up to 465 m, the step by 0.3-0.9 m. So the scan computes
    in float64 throughout (the recursion's per-op overhead dominates: about 13% slower) and
    the IMM fuses its points in float64 (its recursion in float32 then misses by 4 cm at
    worst); outputs are cast back to the inputs' dtype (:func:`narrowed`).
    """
    def widen(value):
        if isinstance(value, dict):
            return {k: widen(v) for k, v in value.items()}
        return value.double() if torch.is_tensor(value) and value.is_floating_point() else value
    return tuple(widen(v) for v in values)


def narrowed(outputs: dict, dtype: torch.dtype) -> dict:
    """The floating ``outputs`` cast back to ``dtype``."""
    return {k: v.to(dtype) if v.is_floating_point() else v for k, v in outputs.items()}


OUT_KEYS = (*keys.COMMON_OUTPUT_KEYS, keys.IMM_PRIOR_PROBABILITIES, keys.IMM_PROBABILITIES, keys.IMM_STATE,
            keys.IMM_COVARIANCE)


def run_imm(models, transition_matrix: Tensor, initial_probabilities: Tensor, z: Tensor, R: Tensor, mask: Tensor,
            dt: Tensor, is_init: Tensor, initial_acceleration_variance: float, carry: dict | None = None,
            wanted=None, native: bool = False) -> dict[str, Tensor]:
    """The IMM over whole sequences.

    The recursion (:func:`recursion`) updates each step once, with the step's points fused
    into one measurement (:func:`~estimators.linalg.fused_measurement`): per model the same
    posterior as the reference's sequential updates, and a likelihood that differs from theirs
    by a factor the same for every model, so the same mode probabilities. The mixtures and,
    where wanted, each point's innovation (the sequential updates from each step's prior)
    follow for all steps at once after the recursion.

    Args:
        models: the motion models.
        transition_matrix: ``[r, r]`` Markov matrix.
        initial_probabilities: ``[r]`` mode probabilities at a track's start.
        carry: the previous step's ``IMM_*`` state keys, ``[N, ...]``, or None.
        wanted: the outputs to return (default all).
        native: run the recursion on its operator (:mod:`estimators.native_recursion`, float64
            on the CPU) instead of in torch.

    Returns:
        The wanted outputs stacked over time, ``[N, T, ...]``, keyed like the reference step's.

    Raises:
        Unfactorable: where an innovation covariance is not positive definite (the caller
            falls back to the reference step, which repairs such tracks in float64).
    """
    wanted = set(OUT_KEYS if wanted is None else wanted)
    dtype = z.dtype
    carried = None if not carry else tuple(carry[k] for k in (keys.IMM_PROBABILITIES, keys.IMM_STATE, keys.IMM_COVARIANCE))
    stacked, updates, z, R = _run_recursion(models, transition_matrix, initial_probabilities, z, R, mask, dt, is_init,
                                            initial_acceleration_variance, carried, native)
    result = {keys.INNOVATION_MASK: updates, keys.IMM_PRIOR_PROBABILITIES: stacked["c_bar"],
              keys.IMM_PROBABILITIES: stacked["probs"], keys.IMM_STATE: stacked["states"], keys.IMM_COVARIANCE: stacked["covs"]}
    if wanted & {keys.PRIOR_STATE, keys.PRIOR_COVARIANCE}:  # the mixtures, all steps at once
        result[keys.PRIOR_STATE], result[keys.PRIOR_COVARIANCE] = combine(stacked["c_bar"], stacked["prior_states"],
                                                                         stacked["prior_covs"])
    covariance_wanted = bool(wanted & {keys.POSTERIOR_COVARIANCE, keys.POSTERIOR_COVARIANCE_KNOWN})
    result[keys.POSTERIOR_STATE], result[keys.POSTERIOR_COVARIANCE] = combine(
        stacked["probs"], stacked["states"], stacked["covs"] if covariance_wanted else None)  # a state loss needs no P
    result[keys.POSTERIOR_COVARIANCE_KNOWN] = all_known((*result[keys.POSTERIOR_STATE].shape, 6), z.device)
    if wanted & set(keys.INNOVATION_KEYS):
        result.update(point_innovations(stacked["c_bar"], stacked["prior_states"], stacked["prior_covs"], z, R, updates))
    return narrowed({k: v for k, v in result.items() if k in wanted and v is not None}, dtype)


def run_kf(model, z: Tensor, R: Tensor, mask: Tensor, dt: Tensor, is_init: Tensor, initial_acceleration_variance: float,
           carry: dict | None = None, wanted=None) -> dict[str, Tensor]:
    """The Kalman filter with motion ``model`` over whole sequences on the recursion's operator
    (an IMM of one mode, in float64): its differentiable path on the CPU (elsewhere
    :func:`estimators.scan.run_kf`, which gives the same). Arguments as :func:`run_imm`'s,
    ``carry`` the previous posterior."""
    wanted = set(keys.COMMON_OUTPUT_KEYS if wanted is None else wanted)
    dtype = z.dtype
    carried = None
    if carry:
        state = carry[keys.POSTERIOR_STATE]
        carried = (torch.ones_like(state[..., :1]), state[..., None, :], carry[keys.POSTERIOR_COVARIANCE][..., None, :, :])
    one = torch.ones((1,), dtype=torch.float64, device=z.device)
    stacked, updates, z, R = _run_recursion([model], one[:, None], one, z, R, mask, dt, is_init, initial_acceleration_variance,
                                            carried, native=True)
    out = {keys.PRIOR_STATE: stacked["prior_states"][:, :, 0], keys.PRIOR_COVARIANCE: stacked["prior_covs"][:, :, 0],
           keys.POSTERIOR_STATE: stacked["states"][:, :, 0], keys.POSTERIOR_COVARIANCE: stacked["covs"][:, :, 0],
           keys.INNOVATION_MASK: updates}
    out[keys.POSTERIOR_COVARIANCE_KNOWN] = all_known(out[keys.POSTERIOR_COVARIANCE].shape, z.device)
    if wanted & set(keys.INNOVATION_KEYS):
        out.update(point_innovations(stacked["c_bar"], stacked["prior_states"], stacked["prior_covs"], z, R, updates))
    return narrowed({k: v for k, v in out.items() if k in wanted}, dtype)


def _run_recursion(models, transition_matrix, initial_probabilities, z, R, mask, dt, is_init, initial_acceleration_variance,
                   carry, native: bool):
    """What :func:`recursion` (or its operator) needs, then it: the start estimates, the fused
    measurements (in float64: see :func:`widened`), ``F`` and ``Q`` of every step and model.
    Returns its stacked outputs, which points update, and ``z``, ``R`` in the outputs' dtype."""
    dtype = torch.float64 if native else z.dtype
    if native:
        z, R, dt = widened(z, R, dt)
        carry = None if carry is None else widened(*carry)
    init_state, init_cov, used = initial_estimate(z, R, mask, initial_acceleration_variance)
    updates = mask & ~(used & is_init[..., None])
    fused_z, fused_R, any_point = fused_measurement(*widened(z, R), updates)
    safe_dt = torch.where(is_init, torch.ones_like(dt), dt)
    transition = torch.stack([m.transition(safe_dt) for m in models], 2)  # [N, T, r, 6, 6], built once
    process_noise = torch.stack([m.process_noise(safe_dt) for m in models], 2)
    inputs = (transition_matrix.to(dtype), initial_probabilities.to(dtype), fused_z.to(dtype), fused_R.to(dtype), any_point,
              is_init, init_state, init_cov, transition, process_noise, carry)
    if native and backends.recursion_serves(transition):
        return native_recursion.recursion(*inputs), updates, z, R
    return recursion(*inputs), updates, z, R


def recursion(transition_matrix: Tensor, initial_probabilities: Tensor, z: Tensor, R: Tensor, valid: Tensor, is_init: Tensor,
              init_state: Tensor, init_cov: Tensor, transition: Tensor, process_noise: Tensor,
              carry: tuple[Tensor, Tensor, Tensor] | None = None) -> dict[str, Tensor]:
    """The IMM's recursion over whole sequences in torch (the reference of its operator,
    :mod:`estimators.native_recursion`): per step, mixing, model-matched prediction, one update
    with the fused measurement, the mode probabilities.

    Args:
        transition_matrix, initial_probabilities: ``[r, r]``, ``[r]``.
        z, R, valid: the fused measurement ``[N, T, 4]``, ``[N, T, 4, 4]`` and where a step has one ``[N, T]``.
        is_init: ``[N, T]``, where a track starts (from ``init_state [N, T, 6]``, ``init_cov [N, T, 6, 6]``).
        transition, process_noise: ``F`` and ``Q`` ``[N, T, r, 6, 6]``.
        carry: the mode probabilities, states and covariances to continue from (``[N, r, ...]``), or None.

    Returns:
        ``c_bar``, ``prior_states``, ``prior_covs``, ``probs``, ``states``, ``covs``, stacked ``[N, T, r, ...]``.
    """
    n, steps, r = z.shape[0], z.shape[1], transition.shape[2]
    # Which steps restart a track or miss a point anywhere in the batch (one host sync): the
    # other steps skip the selections.
    restarts, gaps = torch.stack([is_init.any(0), (~valid).any(0)]).tolist()
    init_probs = initial_probabilities.expand(n, r)
    if carry:
        probs, states, covs = carry
    tiny = torch.finfo(z.dtype).tiny
    failures = []
    out = {k: [] for k in ("c_bar", "prior_states", "prior_covs", "probs", "states", "covs")}
    for t in range(steps):
        start = init_state[:, t, None].expand(n, r, 6), init_cov[:, t, None].expand(n, r, 6, 6)
        if t == 0 and not carry:
            c_bar, states, covs = init_probs, *start
        else:
            c_bar, mixed_states, mixed_covs = mix(probs, states, covs, transition_matrix)
            states, covs = predict(mixed_states, mixed_covs, transition[:, t], process_noise[:, t])
            if restarts[t]:
                restart = is_init[:, t]
                c_bar = torch.where(restart[:, None], init_probs, c_bar)
                states = torch.where(restart[:, None, None], start[0], states)
                covs = torch.where(restart[:, None, None, None], start[1], covs)
        for key, value in (("c_bar", c_bar), ("prior_states", states), ("prior_covs", covs)):
            out[key].append(value)
        step_valid = valid[:, t, None].expand(n, r) if gaps[t] else None
        states, covs, _, _, model_log_likelihood, failed = update(states, covs, z[:, t, None], R[:, t, None], step_valid)
        failures.append(failed)
        log_weights = torch.log_softmax(c_bar.clamp_min(tiny).log() + model_log_likelihood, -1)
        probs = log_weights.exp() if step_valid is None else torch.where(step_valid, log_weights.exp(), c_bar)
        for key, value in (("probs", probs), ("states", states), ("covs", covs)):
            out[key].append(value)
    if steps and bool(torch.stack(failures).any()):
        raise Unfactorable("innovation covariance not positive definite")
    return {k: torch.stack(v, 1) for k, v in out.items()}


def point_innovations(c_bar: Tensor, states: Tensor, covs: Tensor, z: Tensor, R: Tensor, updates: Tensor) -> dict[str, Tensor]:
    """Each point's innovation under the mixture, from every step's prior (``c_bar [N, T, r]``,
    model-matched ``states``, ``covs`` ``[N, T, r, ...]``; one model for the Kalman filter): the
    reference step's sequential updates, all steps at once. Returns the residual, the innovation
    covariance and the log-likelihood of each point ``[N, T, P, ...]``.
    """
    log_weights = c_bar.clamp_min(torch.finfo(c_bar.dtype).tiny).log()
    residuals, covariances, log_likelihoods, failures = [], [], [], []
    for point in range(z.shape[2]):
        valid = updates[:, :, point]
        before = states
        states, covs, _, S, model_log_likelihood, failed = update(
            states, covs, z[:, :, None, point], R[:, :, None, point], valid[..., None].expand_as(log_weights))
        predicted_z, innovation_cov = combine(log_weights.exp(), before[..., :N_OBS], S)
        joint = log_weights + model_log_likelihood
        residuals.append(torch.where(valid[..., None], z[:, :, point] - predicted_z, 0.0))
        covariances.append(innovation_cov)
        log_likelihoods.append(torch.where(valid, torch.logsumexp(joint, -1), 0.0))
        log_weights = torch.where(valid[..., None], torch.log_softmax(joint, -1), log_weights)
        failures.append(failed)
    if bool(torch.stack(failures).any()):
        raise Unfactorable("innovation covariance not positive definite")
    return {keys.INNOVATION_RESIDUAL: torch.stack(residuals, 2), keys.INNOVATION_COVARIANCE: torch.stack(covariances, 2),
            keys.INNOVATION_LOG_LIKELIHOOD: torch.stack(log_likelihoods, 2)}
