"""The Kalman filter over whole sequences as a parallel (associative) scan: its fast
differentiable path.

A linear-Gaussian filter's steps compose associatively (Särkkä and García-Fernández,
"Temporal parallelization of Bayesian smoothers", IEEE TAC 2021): each step ``k`` is an
element ``(A, b, C, η, J)`` describing ``p(x_k | x_{k-1}, y_k)`` and the likelihood of ``y_k``
as a function of ``x_{k-1}``, and the prefix combination of elements ``1..k`` is the filtered
``N(b, C)``. A prefix scan over ``T`` steps takes about ``2⌈log₂ T⌉`` rounds of batched 6x6
algebra instead of ``T`` sequential steps, so autograd records a few hundred operations per
sequence, whatever its length, and training is no longer bound by per-step overhead. It
computes in float64 whatever the inputs' dtype (:func:`~estimators.dense.widened` says why).

Each step's points enter in information form (``Λ = Σ Hᵀ R⁻¹ H``, ``i = Σ Hᵀ R⁻¹ z``): the
sequential updates of the reference step and one update with the summed information give the
same posterior (linear model, independent points). The other outputs (priors, per-point
residuals and innovation covariances, log-likelihoods) follow from the posteriors without
recursion, vectorised over time, and are computed only when asked for. The results equal the
reference step's up to rounding (tested on every output and gradient).

Shapes as in :mod:`estimators.dense`: ``z [N, T, P, 4]``, ``R [N, T, P, 4, 4]``, ``mask [N, T, P]``,
``dt``, ``is_init`` ``[N, T]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from estimators import dense, keys
from estimators.initial import initial_estimate
from estimators.linalg import Unfactorable, point_information

N_OBS = keys.MEASUREMENT_DIM
PRIOR_KEYS = (keys.PRIOR_STATE, keys.PRIOR_COVARIANCE)


def elements(start: Tensor, start_state: Tensor, start_cov: Tensor, transition: Tensor, process_noise: Tensor,
             information: Tensor, vector: Tensor, control: Tensor | None = None) -> tuple[tuple[Tensor, ...], Tensor]:
    """Each step's filtering element ``(A, b, C, η, J)``, and the inverse's info (0: factored).

    A step that starts a track (``start``, from ``N(start_state, start_cov)``) forgets the
    past: ``A = 0``, ``(b, C)`` its posterior, ``η = 0``, ``J = 0``. Any other step predicts
    ``F x_{k-1} + c`` (``c`` a known input, ``control``, or 0) with noise ``Q`` from a known
    ``x_{k-1}`` and updates with ``(Λ, i)``: with ``M = (I + QΛ)⁻¹``, ``A = M F``,
    ``b = M (Q i + c)``, ``C = M Q``, ``η = Fᵀ Mᵀ (i − Λ c)``, ``J = Fᵀ Mᵀ Λ F`` (no inverse of
    ``Q``, which is singular for these models).
    """
    eye = torch.eye(transition.shape[-1], dtype=transition.dtype, device=transition.device)
    s = start[..., None, None]
    prior_cov = torch.where(s, start_cov, process_noise)
    gain_factor, info = torch.linalg.inv_ex(eye + prior_cov @ information)  # M
    covariance = gain_factor @ prior_cov
    covariance = 0.5 * (covariance + covariance.mT)
    offset = torch.where(start[..., None], start_state, 0.0 if control is None else control)
    mean = (covariance @ vector.unsqueeze(-1) + gain_factor @ offset.unsqueeze(-1)).squeeze(-1)
    predicted = gain_factor @ transition
    weighted = transition.mT @ gain_factor.mT  # Fᵀ Mᵀ
    A = torch.where(s, 0.0, predicted)
    if control is not None:
        vector = vector - (information @ control.unsqueeze(-1)).squeeze(-1)
    eta = torch.where(start[..., None], 0.0, (weighted @ vector.unsqueeze(-1)).squeeze(-1))
    J = torch.where(s, 0.0, weighted @ information @ transition)
    return (A, mean, covariance, eta, 0.5 * (J + J.mT)), info


def combine(first: tuple[Tensor, ...], second: tuple[Tensor, ...]) -> tuple[tuple[Tensor, ...], Tensor]:
    """The element of ``first`` followed by ``second`` (the paper's filtering operator), and
    whether an inverse failed."""
    A1, b1, C1, eta1, J1 = first
    _, _, _, eta2, J2 = second
    b, C, W, A2W, failed = absorb(b1, C1, second)
    A1tWt = A1.mT @ W.mT  # (I + J₂C₁)⁻¹ = Wᵀ
    eta = (A1tWt @ (eta2 - (J2 @ b1.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1) + eta1
    J = A1tWt @ J2 @ A1 + J1
    return (A2W @ A1, b, C, eta, 0.5 * (J + J.mT)), failed


def absorb(b1: Tensor, C1: Tensor, second: tuple[Tensor, ...]):
    """The mean and covariance of :func:`combine`: all of it where ``first`` is a filtered
    prefix (``A₁ = 0``: its ``η``, ``J`` never matter). Also returns ``W = (I + C₁J₂)⁻¹``,
    ``A₂W`` and whether the inverse failed."""
    A2, b2, C2, eta2, J2 = second
    eye = torch.eye(C1.shape[-1], dtype=C1.dtype, device=C1.device)
    W, info = torch.linalg.inv_ex(eye + C1 @ J2)
    A2W = A2 @ W
    b = (A2W @ (b1 + (C1 @ eta2.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1) + b2
    C = A2W @ C1 @ A2.mT + C2
    return b, 0.5 * (C + C.mT), W, A2W, (info != 0).any()


def prefix_scan(items: tuple[Tensor, ...]) -> tuple[Tensor, Tensor, Tensor]:
    """The filtered mean and covariance of every prefix of ``items`` along dim 1, and whether
    an inverse failed; the first element must start every track (``A = 0``).

    Odd-even recursive, as Blelloch's work-efficient scan: about ``2T`` combinations in
    ``2⌈log₂ T⌉`` rounds (the pairs combined, their prefixes by recursion, the even steps
    absorbed into the prefix before them).
    """
    steps = items[0].shape[1]
    if steps == 1:
        return items[1], items[2], torch.zeros((), dtype=torch.bool, device=items[1].device)
    pairs = steps // 2
    combined, pair_failed = combine(tuple(x[:, 0:2 * pairs:2] for x in items), tuple(x[:, 1:2 * pairs:2] for x in items))
    odd_mean, odd_cov, sub_failed = prefix_scan(combined)  # the prefixes up to steps 1, 3, 5, ...
    before = (steps - 1) // 2  # even steps 2, 4, ...: the prefix up to the step before, then the step
    even_mean, even_cov, _, _, even_failed = absorb(odd_mean[:, :before], odd_cov[:, :before],
                                                    tuple(x[:, 2::2] for x in items))
    return (_weave(items[1][:, :1], even_mean, odd_mean), _weave(items[2][:, :1], even_cov, odd_cov),
            pair_failed | sub_failed | even_failed)


def _weave(first: Tensor, later_even: Tensor, odd: Tensor) -> Tensor:
    """Steps ``0, 1, 2, ...`` from step 0, the even steps after it and the odd steps."""
    even = torch.cat([first, later_even], 1)
    pairs = odd.shape[1]
    woven = torch.stack([even[:, :pairs], odd], 2).flatten(1, 2)
    return torch.cat([woven, even[:, pairs:]], 1)


def run_kf(model, z: Tensor, R: Tensor, mask: Tensor, dt: Tensor, is_init: Tensor, initial_acceleration_variance: float,
           carry: dict | None = None, wanted=None, control: Tensor | None = None,
           start_acceleration: Tensor | None = None) -> dict[str, Tensor]:
    """The Kalman filter with motion ``model`` over whole sequences (in float64, see
    :func:`~estimators.dense.widened`); the outputs in ``wanted``
    (default all of the schema's), stacked over time ``[N, T, ...]``, keyed like the reference step's.

    ``control [N, T, 6]`` is a known input added to each step's prediction, and
    ``start_acceleration [N, T, 2]`` a known acceleration a track starts with (the oracle's).

    Raises:
        Unfactorable: where a step's algebra cannot be factored (the caller falls back to the
            reference step, which repairs such tracks in float64).
    """
    wanted = set(keys.COMMON_OUTPUT_KEYS if wanted is None else wanted)
    dtype = z.dtype
    z, R, dt, carry, control, start_acceleration = dense.widened(z, R, dt, carry, control, start_acceleration)
    init_state, init_cov, used = initial_estimate(z, R, mask, initial_acceleration_variance)
    if start_acceleration is not None:
        init_state = torch.cat([init_state[..., :keys.ACCELERATION.start], start_acceleration], -1)
    updates = mask & ~(used & is_init[..., None])
    safe_dt = torch.where(is_init, torch.ones_like(dt), dt)
    transition, process_noise = model.transition(safe_dt), model.process_noise(safe_dt)  # [N, T, 6, 6]
    start = is_init.clone()
    if carry:
        # A carried track's first step starts from its prediction.
        previous_state, previous_cov = carry[keys.POSTERIOR_STATE], carry[keys.POSTERIOR_COVARIANCE]
        carried_state, carried_cov = dense.predict(previous_state, previous_cov, transition[:, 0], process_noise[:, 0])
        if control is not None:
            carried_state = carried_state + control[:, 0]
        first = is_init[:, 0]
        init_state = torch.cat([torch.where(first[:, None], init_state[:, 0], carried_state)[:, None], init_state[:, 1:]], 1)
        init_cov = torch.cat([torch.where(first[:, None, None], init_cov[:, 0], carried_cov)[:, None], init_cov[:, 1:]], 1)
        start[:, 0] = True
    information, vector, _ = point_information(z, R, updates)
    pad = transition.shape[-1] - N_OBS  # H = [I₄ 0]: Hᵀ Λ H and Hᵀ i
    information, vector = F.pad(information, (0, pad, 0, pad)), F.pad(vector, (0, pad))
    items, info = elements(start, init_state, init_cov, transition, process_noise, information, vector, control)
    state, cov, scan_failed = prefix_scan(items)
    if bool(scan_failed | (info != 0).any()):
        raise Unfactorable("a step's information could not be combined")
    out = {keys.POSTERIOR_STATE: state, keys.POSTERIOR_COVARIANCE: cov, keys.INNOVATION_MASK: updates,
           keys.POSTERIOR_COVARIANCE_KNOWN: torch.ones_like(cov, dtype=torch.bool)}
    if wanted & {*PRIOR_KEYS, *keys.INNOVATION_KEYS}:
        # The prior of step k is step k-1's posterior predicted (or the track's start).
        predicted_state, predicted_cov = dense.predict(state[:, :-1], cov[:, :-1], transition[:, 1:], process_noise[:, 1:])
        if control is not None:
            predicted_state = predicted_state + control[:, 1:]
        s = start[:, 1:]
        prior_state = torch.cat([init_state[:, :1], torch.where(s[..., None], init_state[:, 1:], predicted_state)], 1)
        prior_cov = torch.cat([init_cov[:, :1], torch.where(s[..., None, None], init_cov[:, 1:], predicted_cov)], 1)
        out.update({keys.PRIOR_STATE: prior_state, keys.PRIOR_COVARIANCE: prior_cov})
    if wanted & set(keys.INNOVATION_KEYS):  # the IMM's, with one model of weight 1: the same algebra
        one = torch.ones_like(dt)[..., None]
        out.update(dense.point_innovations(one, out[keys.PRIOR_STATE][:, :, None], out[keys.PRIOR_COVARIANCE][:, :, None],
                                           z, R, updates))
    return dense.narrowed({k: v for k, v in out.items() if k in wanted}, dtype)
