"""Whole sequences of the IMM (and of a Kalman filter, as its one-mode case): the filters' fast
torch form, differentiable, for the default measurement model.

The reference step (:mod:`estimators.kalman`, :mod:`estimators.imm`) updates once per point,
and a rollout calls it once per step. Here each step updates once, with its points fused
(:func:`~estimators.equations.fused_update`), ``F(dt)``, ``Q(dt)``, the start estimates and the
fused measurements of every step are built once per sequence, and each point's innovation is
computed after the recursion for all steps at once. The recursion runs either on the CPU
operator of :mod:`estimators.ops.recursion` (float64, its adjoint written by hand) or in
torch on ``[N, r, 6, 6]`` tensors (batched matmul, Cholesky, triangular solves: a few dozen
operations a step whatever the batch; CUDA, no compiler, ``native=False``). The results
equal the reference step's up to rounding (tested on every output and gradient).

Shapes: ``z [N, T, P, 4]``, ``R [N, T, P, 4, 4]``, ``mask [N, T, P]``, ``dt`` and ``is_init``
``[N, T]``; a model axis ``r`` sits after ``N`` inside the recurrence.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from estimators import keys
from estimators.ops import recursion as ops_recursion
from estimators.equations import (Unfactorable, combine, fused_measurement, fused_update, initial_estimate, mix,
                                  mode_probabilities, predict)
from estimators.ops.filters import all_known

N_OBS = keys.MEASUREMENT_DIM
LOG_2PI = math.log(2 * math.pi)


def widened(*values):
    """Each floating tensor (or dict of them) in float64, others as they are.

    The whole-sequence form reassociates the reference step's algebra (each step's points
    fused by inverting their R), and on real clusters, whose Doppler-only velocity makes R
    nearly singular (cond ~1e4), that loses far more in float32 than the sequential step does
    (a parallel scan over the steps, tried earlier, missed the float64 filter by up to 465 m
    on the default study's validation windows, the step by 0.3-0.9 m). So the points are fused
    in float64 (the recursion in float32 then misses by 4 cm at worst), the operator computes
    in float64 throughout, and outputs are cast back to the inputs' dtype (:func:`narrowed`).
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
    into one measurement (:func:`~estimators.equations.fused_measurement`): per model the same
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
        native: run the recursion on its operator (:mod:`estimators.ops.recursion`, float64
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
           carry: dict | None = None, wanted=None, native: bool = False, control: Tensor | None = None,
           start_acceleration: Tensor | None = None) -> dict[str, Tensor]:
    """The Kalman filter with motion ``model`` over whole sequences, as an IMM of one mode.
    Arguments as :func:`run_imm`'s, ``carry`` the previous posterior; ``control [N, T, 6]`` a
    known input added to each step's prediction and ``start_acceleration [N, T, 2]`` a known
    acceleration a track starts with (the oracle's; both in torch only)."""
    wanted = set(keys.COMMON_OUTPUT_KEYS if wanted is None else wanted)
    dtype = z.dtype
    carried = None
    if carry:
        state = carry[keys.POSTERIOR_STATE]
        carried = (torch.ones_like(state[..., :1]), state[..., None, :], carry[keys.POSTERIOR_COVARIANCE][..., None, :, :])
    one = torch.ones((1,), dtype=torch.float64, device=z.device)
    stacked, updates, z, R = _run_recursion([model], one[:, None], one, z, R, mask, dt, is_init, initial_acceleration_variance,
                                            carried, native, control, start_acceleration)
    out = {keys.PRIOR_STATE: stacked["prior_states"][:, :, 0], keys.PRIOR_COVARIANCE: stacked["prior_covs"][:, :, 0],
           keys.POSTERIOR_STATE: stacked["states"][:, :, 0], keys.POSTERIOR_COVARIANCE: stacked["covs"][:, :, 0],
           keys.INNOVATION_MASK: updates}
    out[keys.POSTERIOR_COVARIANCE_KNOWN] = all_known(out[keys.POSTERIOR_COVARIANCE].shape, z.device)
    if wanted & set(keys.INNOVATION_KEYS):
        out.update(point_innovations(stacked["c_bar"], stacked["prior_states"], stacked["prior_covs"], z, R, updates))
    return narrowed({k: v for k, v in out.items() if k in wanted}, dtype)


def _run_recursion(models, transition_matrix, initial_probabilities, z, R, mask, dt, is_init, initial_acceleration_variance,
                   carry, native: bool, control: Tensor | None = None, start_acceleration: Tensor | None = None):
    """What :func:`recursion` (or its operator) needs, then it: the start estimates, the fused
    measurements (in float64: see :func:`widened`), ``F`` and ``Q`` of every step and model.
    Returns its stacked outputs, which points update, and ``z``, ``R`` in the outputs' dtype."""
    dtype = torch.float64 if native else z.dtype
    if native:
        z, R, dt = widened(z, R, dt)
        carry = None if carry is None else widened(*carry)
    init_state, init_cov, used = initial_estimate(z, R, mask, initial_acceleration_variance)
    if start_acceleration is not None:
        init_state = torch.cat([init_state[..., :keys.ACCELERATION.start], start_acceleration.to(init_state.dtype)], -1)
    updates = mask & ~(used & is_init[..., None])
    fused_z, fused_R, any_point = fused_measurement(*widened(z, R), updates)
    safe_dt = torch.where(is_init, torch.ones_like(dt), dt)
    transition = torch.stack([m.transition(safe_dt) for m in models], 2)  # [N, T, r, 6, 6], built once
    process_noise = torch.stack([m.process_noise(safe_dt) for m in models], 2)
    inputs = (transition_matrix.to(dtype), initial_probabilities.to(dtype), fused_z.to(dtype), fused_R.to(dtype), any_point,
              is_init, init_state, init_cov, transition, process_noise, carry)
    if native:  # estimators.backends.sequence_path chose the operator
        return ops_recursion.recursion(*inputs), updates, z, R
    return recursion(*inputs, control=control), updates, z, R


def recursion(transition_matrix: Tensor, initial_probabilities: Tensor, z: Tensor, R: Tensor, valid: Tensor, is_init: Tensor,
              init_state: Tensor, init_cov: Tensor, transition: Tensor, process_noise: Tensor,
              carry: tuple[Tensor, Tensor, Tensor] | None = None, control: Tensor | None = None) -> dict[str, Tensor]:
    """The IMM's recursion over whole sequences in torch (the reference of its operator,
    :mod:`estimators.ops.recursion`): per step, mixing, each mode's prediction, one update
    with the fused measurement, the mode probabilities. With one mode (a Kalman filter) the
    mixing and the probabilities are the identity and are skipped.

    Args:
        transition_matrix, initial_probabilities: ``[r, r]``, ``[r]``.
        z, R, valid: the fused measurement ``[N, T, 4]``, ``[N, T, 4, 4]`` and where a step has one ``[N, T]``.
        is_init: ``[N, T]``, where a track starts (from ``init_state [N, T, 6]``, ``init_cov [N, T, 6, 6]``).
        transition, process_noise: ``F`` and ``Q`` ``[N, T, r, 6, 6]``.
        carry: the mode probabilities, states and covariances to continue from (``[N, r, ...]``), or None.
        control: a known input ``[N, T, 6]`` added to every mode's prediction, or None.

    Returns:
        ``c_bar``, ``prior_states``, ``prior_covs``, ``probs``, ``states``, ``covs``, stacked ``[N, T, r, ...]``.
    """
    n, steps, r = z.shape[0], z.shape[1], transition.shape[2]
    # Which steps restart a track or miss a point anywhere in the batch (one host sync): the
    # other steps skip the selections.
    restarts, gaps = torch.stack([is_init.any(0), (~valid).any(0)]).tolist()
    init_probs = initial_probabilities.expand(n, r)
    tiny = torch.finfo(z.dtype).tiny
    # The loop works on [N r, ...] matrices (bmm's own layout: a few microseconds less per
    # operation than matmul's broadcasting, which at tens of tracks is the cost of a step).
    flat = lambda t: t.reshape(n * r, *t.shape[2:])  # noqa: E731
    F, Q = transition.transpose(0, 1).reshape(steps, n * r, 6, 6), process_noise.transpose(0, 1).reshape(steps, n * r, 6, 6)
    z_t = z.transpose(0, 1).repeat_interleave(r, 1)[..., None]  # [T, N r, 4, 1]
    R_t = R.transpose(0, 1).repeat_interleave(r, 1)
    u_t = None if control is None else control.transpose(0, 1).repeat_interleave(r, 1)[..., None]
    if carry:
        probs, states, covs = carry[0], flat(carry[1])[..., None], flat(carry[2])
    eye = torch.eye(N_OBS, dtype=z.dtype, device=z.device)
    failures = []
    out = {k: [] for k in ("prior_states", "prior_covs", "c_bar", "states", "covs", "probs")}
    for t in range(steps):
        if t == 0 and not carry:
            c_bar = init_probs
            states = init_state[:, t, None].expand(n, r, 6).reshape(n * r, 6, 1)
            covs = init_cov[:, t, None].expand(n, r, 6, 6).reshape(n * r, 6, 6)
        else:
            if r == 1:
                c_bar = probs
            else:
                c_bar, mixed_states, mixed_covs = mix(probs, states.reshape(n, r, 6), covs.reshape(n, r, 6, 6),
                                                         transition_matrix)
                states, covs = flat(mixed_states)[..., None], flat(mixed_covs)
            states = torch.bmm(F[t], states) if u_t is None else torch.baddbmm(u_t[t], F[t], states)
            covs = torch.baddbmm(Q[t], torch.bmm(F[t], covs), F[t].mT)
            covs = 0.5 * (covs + covs.mT)
            if restarts[t]:
                restart = is_init[:, t].repeat_interleave(r)
                c_bar = torch.where(is_init[:, t, None], init_probs, c_bar)
                states = torch.where(restart[:, None, None], init_state[:, t].repeat_interleave(r, 0)[..., None], states)
                covs = torch.where(restart[:, None, None], init_cov[:, t].repeat_interleave(r, 0), covs)
        out["prior_states"].append(states)
        out["prior_covs"].append(covs)
        out["c_bar"].append(c_bar)
        # fused_update's algebra on the flat layout: L⁻¹ [H P | ν] gives U and w.
        step_valid = valid[:, t].repeat_interleave(r) if gaps[t] else None
        noise = R_t[t] if step_valid is None else torch.where(step_valid[:, None, None], R_t[t], eye)
        cholesky, info = torch.linalg.cholesky_ex(covs[:, :N_OBS, :N_OBS] + noise)
        solved = torch.linalg.solve_triangular(cholesky, torch.cat([covs[:, :N_OBS], z_t[t] - states[:, :N_OBS]], -1),
                                               upper=False)
        factor, whitened = solved[..., :-1], solved[..., -1:]
        new_states = torch.baddbmm(states, factor.mT, whitened)
        new_covs = torch.baddbmm(covs, factor.mT, factor, alpha=-1)
        if step_valid is not None:
            new_states = torch.where(step_valid[:, None, None], new_states, states)
            new_covs = torch.where(step_valid[:, None, None], new_covs, covs)
        states, covs = new_states, new_covs
        failures.append(info)
        if r == 1:
            probs = c_bar
        else:
            log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
            log_likelihood = (-0.5 * (whitened.square().sum((-2, -1)) + log_det)).view(n, r)  # up to a constant
            log_weights = torch.log_softmax(c_bar.clamp_min(tiny).log() + log_likelihood, -1)
            probs = log_weights.exp() if step_valid is None else torch.where(valid[:, t, None], log_weights.exp(), c_bar)
        out["states"].append(states)
        out["covs"].append(covs)
        out["probs"].append(probs)
    if steps and bool((torch.stack(failures) != 0).any()):
        raise Unfactorable("innovation covariance not positive definite")
    shapes = {"prior_states": (6,), "prior_covs": (6, 6), "states": (6,), "covs": (6, 6)}
    return {k: torch.stack(v).reshape(steps, n, r, *shapes[k]).transpose(0, 1) if k in shapes else torch.stack(v, 1)
            for k, v in out.items()}


def point_innovations(c_bar: Tensor, states: Tensor, covs: Tensor, z: Tensor, R: Tensor, updates: Tensor) -> dict[str, Tensor]:
    """Each point's innovation under the mixture, from every step's prior (``c_bar [N, T, r]``,
    model-matched ``states``, ``covs`` ``[N, T, r, ...]``; one model for the Kalman filter): the
    reference step's sequential updates, all steps at once. Returns the residual, the innovation
    covariance and the log-likelihood of each point ``[N, T, P, ...]``.
    """
    one_mode = c_bar.shape[-1] == 1
    log_weights = c_bar.clamp_min(torch.finfo(c_bar.dtype).tiny).log()
    residuals, covariances, log_likelihoods, failures = [], [], [], []
    for point in range(z.shape[2]):
        valid = updates[:, :, point]
        before = states
        states, covs, residual, S, model_log_likelihood, info = fused_update(
            states, covs, z[:, :, None, point], R[:, :, None, point], valid[..., None].expand_as(log_weights))
        failures.append(info)
        if one_mode:  # the mixture is the mode
            residuals.append(residual[:, :, 0])
            covariances.append(S[:, :, 0])
            log_likelihoods.append(model_log_likelihood[:, :, 0])
            continue
        predicted_z, innovation_cov = combine(log_weights.exp(), before[..., :N_OBS], S)
        residuals.append(torch.where(valid[..., None], z[:, :, point] - predicted_z, 0.0))
        covariances.append(innovation_cov)
        log_weights, log_likelihood = mode_probabilities(log_weights, model_log_likelihood, valid)
        log_likelihoods.append(log_likelihood)
    if bool((torch.stack(failures) != 0).any()):
        raise Unfactorable("innovation covariance not positive definite")
    return {keys.INNOVATION_RESIDUAL: torch.stack(residuals, 2), keys.INNOVATION_COVARIANCE: torch.stack(covariances, 2),
            keys.INNOVATION_LOG_LIKELIHOOD: torch.stack(log_likelihoods, 2)}
