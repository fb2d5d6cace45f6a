"""The filters' equations in torch: the reference every fast path is tested against.

Dense and batched: every function takes tensors with any leading dims (tracks, and the IMM's
mode axis), is differentiable and runs on any device. Read top to bottom, it is one step of
each filter:

* a track starts (:func:`initial_estimate`), or the previous posterior is predicted
  (:func:`predict`; the IMM mixes first, :func:`mix`);
* each of the step's points updates in turn (:func:`sequential_updates`): :func:`kalman_update` (Joseph form, ``H`` the
  measurement model's Jacobian at the prior: an EKF for a nonlinear model) or
  :func:`unscented_update` (:class:`SigmaPoints` through ``h``), each from its predicted
  measurement (:func:`linearised_measurement`, :func:`unscented_measurement`: what a tracker
  gates with);
* the IMM's mode probabilities follow from the updates' log-likelihoods
  (:func:`mode_probabilities`) and its mixture is moment matched (:func:`combine`; its
  predicted measurement and innovation covariance, angles wrapped, :func:`combine_measurements`).

The whole-sequence forms (:mod:`estimators.dense`) take one shortcut: with ``H = [I₄ 0]`` and
independent points, one update with the step's points fused (:func:`fused_measurement`,
:func:`fused_update`) gives the sequential updates' posterior.

Example:
    >>> import torch
    >>> from estimators.measurements import Position
    >>> out = kalman_update(torch.zeros(1, 6), torch.eye(6)[None], torch.ones(1, 2), torch.eye(2)[None],
    ...                     torch.ones(1, dtype=torch.bool), Position(), {})
    >>> [round(v, 6) for v in out["state"][0, :2].tolist()]   # prior and measurement of equal weight
    [0.5, 0.5]
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from estimators import keys
from estimators.config import Configurable

LOG_2PI = math.log(2 * math.pi)
N_OBS = keys.MEASUREMENT_DIM


class Unfactorable(RuntimeError):
    """A covariance a fast path needed to factorise was not positive definite: the estimator
    redoes the work on its reference step, which repairs such tracks in float64."""


def symmetrise(matrix: Tensor) -> Tensor:
    """``(M + Mᵀ) / 2`` of ``[*B, n, n]``."""
    return 0.5 * (matrix + matrix.mT)


def is_positive_definite(matrix: Tensor) -> Tensor:
    """``[*B, n, n] -> [*B]`` bool: finite and Cholesky-factorable."""
    finite = torch.isfinite(matrix).flatten(-2).all(-1)
    return finite & (torch.linalg.cholesky_ex(torch.where(finite[..., None, None], matrix, 1.0)).info == 0)


def select(value: Tensor, index: Tensor) -> Tensor:
    """``value[..., index[...], ...]``: one entry of dim ``index.ndim`` per leading position,
    ``[*L, P, *rest] -> [*L, *rest]``. A gather over explicit expands (``take_along_dim``'s
    broadcast fixes the batch size under ``torch.export``)."""
    lead = index.ndim
    expanded = index.reshape(*index.shape, *[1] * (value.ndim - lead)).expand(*index.shape, 1, *value.shape[lead + 1:])
    return value.gather(lead, expanded).squeeze(lead)


def initial_estimate(z: Tensor, R: Tensor, mask: Tensor, acceleration_variance: float, measurement=None,
                     context: dict | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """A track's start from its first real point: ``x = (z, 0, 0)``, ``P = diag(R, σ_a² I₂)``.

    The step's other points then update it in turn, which gives the exact posterior under a
    flat prior on position and velocity. With a ``measurement`` model, position and velocity
    come from its ``initial_state`` of the first point (``context``: its entries ``[*B, P, k]``).

    Returns ``state [*B, 6]``, ``covariance [*B, 6, 6]`` and ``used [*B, P]``, true at the point
    the start consumed.
    """
    context = context or {}
    if mask.shape[-1] == 1:  # the first point is the only one: no gather needed
        used, z0, R0 = mask, z[..., 0, :], R[..., 0, :, :]
        context0 = {k: v[..., 0, :] for k, v in context.items()}
    else:
        first = mask.to(torch.int8).argmax(-1)  # index of the first real point
        used = torch.nn.functional.one_hot(first, mask.shape[-1]).bool() & mask
        z0, R0 = select(z, first), select(R, first)
        context0 = {k: select(v, first) for k, v in context.items()}
    if measurement is not None:
        z0, R0 = measurement.initial_state(z0, R0, context0)
    batch = z.shape[:-2]
    state = torch.cat([z0, z0.new_zeros(*batch, 2)], dim=-1)
    # Assembled from blocks, not written in place: a traced program then holds operations only
    # (torch.export cannot save the tensor constants an in-place fill lifts).
    acceleration = torch.diag_embed(torch.full_like(z0[..., :2], float(acceleration_variance)))
    covariance = torch.cat([torch.cat([R0, R0.new_zeros(*batch, N_OBS, 2)], -1),
                            torch.cat([R0.new_zeros(*batch, 2, N_OBS), acceleration], -1)], -2)
    return state, covariance, used


def predict(state: Tensor, covariance: Tensor, transition: Tensor, process_noise: Tensor,
            control: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``x⁻ = F x + c`` (``c`` a known input, or none) and ``P⁻ = F P Fᵀ + Q``, symmetrised."""
    predicted = (transition @ state.unsqueeze(-1)).squeeze(-1)
    if control is not None:
        predicted = predicted + control
    return predicted, symmetrise(transition @ covariance @ transition.mT + process_noise)


def _padded_R(R: Tensor, valid: Tensor) -> Tensor:
    """Padding may hold any R: the identity there keeps every Cholesky (and gradient) finite."""
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    return torch.where(valid[..., None, None], R, eye)


def _gain_and_likelihood(state, z, measurement, predicted, cross, innovation_covariance):
    """``K = C S⁻¹`` from the state-measurement cross covariance ``C``, the posterior mean and
    ``log N(ν; 0, S)``: Cholesky solves, no inverse."""
    cholesky = torch.linalg.cholesky_ex(innovation_covariance).L
    gain = torch.cholesky_solve(cross.mT, cholesky).mT  # K = C S⁻¹ (S symmetric)
    residual = measurement.residual(z, predicted)
    new_state = state + (gain @ residual.unsqueeze(-1)).squeeze(-1)
    whitened = torch.linalg.solve_triangular(cholesky, residual.unsqueeze(-1), upper=False).squeeze(-1)
    log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
    log_likelihood = -0.5 * (whitened.square().sum(-1) + log_det + measurement.dim * LOG_2PI)
    return gain, residual, new_state, log_likelihood


def _where_valid(state, covariance, valid, new_state, new_covariance, predicted, residual, innovation_covariance,
                 log_likelihood) -> dict:
    v = valid[..., None]
    return {
        "state": torch.where(v, new_state, state),
        "covariance": torch.where(v[..., None], symmetrise(new_covariance), covariance),
        "predicted": predicted,
        "residual": torch.where(v, residual, 0.0),
        "innovation_covariance": innovation_covariance,
        "log_likelihood": torch.where(valid, log_likelihood, 0.0),
    }


def linearised_measurement(state: Tensor, covariance: Tensor, R: Tensor, measurement, context: dict):
    """The prior's predicted measurement, linearised at its mean: ``ẑ = h(x)``, ``H = ∂h/∂x (x)``,
    the cross covariance ``P Hᵀ`` and ``S = H P Hᵀ + R`` (the first half of :func:`kalman_update`,
    and what a tracker's gate needs)."""
    predicted = measurement.h(state, context)
    H = measurement.jacobian(state, context)
    cross = covariance @ H.mT  # P Hᵀ
    return predicted, H, cross, symmetrise(H @ cross + R)


def kalman_update(state: Tensor, covariance: Tensor, z: Tensor, R: Tensor, valid: Tensor, measurement,
                  context: dict) -> dict:
    """One Kalman update where ``valid``, linearised at the prior (the EKF's, exact for a linear model).

    ``ẑ = h(x⁻)``, ``H = ∂h/∂x (x⁻)``, ``S = H P Hᵀ + R``, ``K = P Hᵀ S⁻¹``, ``x⁺ = x⁻ + K ν``,
    ``P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ`` (Joseph form: positive semi-definite whatever ``K``).

    Args:
        state ``[*B, 6]``, covariance ``[*B, 6, 6]``: this update's prior.
        z ``[*B, n]``, R ``[*B, n, n]``: the point and its noise; valid ``[*B]`` bool (elsewhere
            the prior passes through).
        measurement: a :class:`~estimators.measurements.MeasurementModel`; context: its
            entries ``[*B, k]``.

    Returns a dict: ``state``, ``covariance``, ``predicted`` (``ẑ``), ``residual`` (``ν``, angles
    wrapped; 0 where not valid), ``innovation_covariance`` (``S``) and ``log_likelihood``
    (``log N(ν; 0, S)``, 0 where not valid).
    """
    R = _padded_R(R, valid)
    predicted, H, cross, innovation_covariance = linearised_measurement(state, covariance, R, measurement, context)
    gain, residual, new_state, log_likelihood = _gain_and_likelihood(state, z, measurement, predicted, cross,
                                                                     innovation_covariance)
    identity_minus_kh = torch.eye(state.shape[-1], dtype=state.dtype, device=state.device) - gain @ H
    new_covariance = identity_minus_kh @ covariance @ identity_minus_kh.mT + gain @ R @ gain.mT
    return _where_valid(state, covariance, valid, new_state, new_covariance, predicted, residual, innovation_covariance,
                        log_likelihood)


class SigmaPoints(Configurable):
    """Van der Merwe's scaled sigma points (Julier & Uhlmann's scaled unscented transform).

    ``2n + 1`` points ``x``, ``x ± √(n+λ) Lᵢ`` (``L`` the Cholesky factor of ``P``, ``Lᵢ`` its
    columns), ``λ = α²(n+κ) − n``; mean weights ``λ/(n+λ)`` and ``1/(2(n+λ))``, covariance
    weights the same except the centre's, ``λ/(n+λ) + 1 − α² + β``. The parameters mean what
    they mean in filterpy's ``MerweScaledSigmaPoints``.

    Args:
        alpha: spread of the points around the mean (0 < α ≤ 1).
        beta: prior knowledge of the distribution (2 is optimal for a Gaussian).
        kappa: secondary scaling (often 0 or 3 − n).

    Example:
        >>> import torch
        >>> points, wm, wc = SigmaPoints(alpha=1.0, kappa=0.0).points(torch.zeros(6), torch.eye(6))
        >>> points.shape, round(float(wm.sum()), 6)
        (torch.Size([13, 6]), 1.0)
    """

    def __init__(self, alpha: float = 0.5, beta: float = 2.0, kappa: float = 0.0) -> None:
        if not 0 < alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {alpha}")
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)

    def scale(self, n: int) -> float:
        """``n + λ``; it must be positive for the points to exist."""
        scale = self.alpha**2 * (n + self.kappa)
        if not scale > 0:
            raise ValueError(f"alpha^2 (n + kappa) must be positive, got {scale} for n = {n}")
        return scale

    def weights(self, n: int, dtype, device) -> tuple[Tensor, Tensor]:
        """Mean and covariance weights, each ``[2n + 1]``."""
        scale = self.scale(n)
        lam = scale - n
        # Built from blocks, not filled in place: a traced program (estimators.export) then
        # holds no tensor constant, which torch.export.save refuses inside the float64 repair.
        rest = torch.full((2 * n,), 0.5 / scale, dtype=dtype, device=device)
        mean = torch.cat([torch.full((1,), lam / scale, dtype=dtype, device=device), rest])
        cov = torch.cat([torch.full((1,), lam / scale + 1 - self.alpha**2 + self.beta, dtype=dtype, device=device), rest])
        return mean, cov

    def points(self, state: Tensor, covariance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The points ``[*B, 2n + 1, n]`` of ``N(state, covariance)`` and the two weights."""
        n = state.shape[-1]
        offsets = torch.linalg.cholesky_ex(self.scale(n) * covariance).L.mT  # rows: the columns of L
        points = torch.cat([state.unsqueeze(-2), state.unsqueeze(-2) + offsets, state.unsqueeze(-2) - offsets], -2)
        return (points, *self.weights(n, state.dtype, state.device))

    def __repr__(self) -> str:
        return f"SigmaPoints(alpha={self.alpha:g}, beta={self.beta:g}, kappa={self.kappa:g})"


def unscented_mean(measurement, values: Tensor, weights: Tensor) -> Tensor:
    """The weighted mean of ``values [*B, k, n]`` over its points, angles taken relative to the
    first point (so a spread across ±π averages correctly)."""
    reference = values[..., 0, :]
    offsets = measurement.residual(values, reference.unsqueeze(-2))
    return reference + (weights[:, None] * offsets).sum(-2)


def unscented_measurement(state: Tensor, covariance: Tensor, R: Tensor, measurement, context: dict,
                          sigma_points: SigmaPoints):
    """The prior's predicted measurement by the unscented transform: ``ẑ = Σ wᵐ h(χᵢ)``, the
    cross covariance ``C = Σ wᶜ (χᵢ − x)(h(χᵢ) − ẑ)ᵀ`` and ``S = Σ wᶜ (h(χᵢ) − ẑ)(…)ᵀ + R``
    (the first half of :func:`unscented_update`, and what a tracker's gate needs)."""
    points, mean_weights, cov_weights = sigma_points.points(state, covariance)
    point_context = {k: v.unsqueeze(-2).expand(*points.shape[:-1], v.shape[-1]) for k, v in context.items()}
    values = measurement.h(points, point_context)
    predicted = unscented_mean(measurement, values, mean_weights)
    spread = measurement.residual(values, predicted.unsqueeze(-2))
    deviation = points - state.unsqueeze(-2)
    innovation_covariance = symmetrise((cov_weights[:, None] * spread).mT @ spread + R)
    return predicted, (cov_weights[:, None] * deviation).mT @ spread, innovation_covariance


def unscented_update(state: Tensor, covariance: Tensor, z: Tensor, R: Tensor, valid: Tensor, measurement,
                     context: dict, sigma_points: SigmaPoints) -> dict:
    """One unscented Kalman update: sigma points of the prior through ``h``.

    ``ẑ = Σ wᵐ h(χᵢ)``, ``S = Σ wᶜ (h(χᵢ) − ẑ)(…)ᵀ + R``, ``C = Σ wᶜ (χᵢ − x)(h(χᵢ) − ẑ)ᵀ``,
    ``K = C S⁻¹``, ``P⁺ = P − K S Kᵀ``. The points are drawn from this update's prior (the
    previous update's posterior for a step's later points). Arguments and result as
    :func:`kalman_update`'s.
    """
    R = _padded_R(R, valid)
    predicted, cross, innovation_covariance = unscented_measurement(state, covariance, R, measurement, context,
                                                                    sigma_points)
    gain, residual, new_state, log_likelihood = _gain_and_likelihood(state, z, measurement, predicted, cross,
                                                                     innovation_covariance)
    new_covariance = covariance - gain @ innovation_covariance @ gain.mT
    return _where_valid(state, covariance, valid, new_state, new_covariance, predicted, residual, innovation_covariance,
                        log_likelihood)


def measurement_update(state, covariance, z, R, valid, measurement, context, sigma_points: SigmaPoints | None = None):
    """:func:`unscented_update` with ``sigma_points``, else :func:`kalman_update`."""
    if sigma_points is None:
        return kalman_update(state, covariance, z, R, valid, measurement, context)
    return unscented_update(state, covariance, z, R, valid, measurement, context, sigma_points)


def sequential_updates(state, covariance, z, R, valid, measurement, context,
                       sigma_points: SigmaPoints | None = None) -> tuple[Tensor, Tensor, list[dict]]:
    """A step's points ``z [*B, P, n]`` (``R``, ``valid [*B, P]``, ``context`` entries ``[*B, P, k]``)
    in turn, each :func:`measurement_update` from the previous one's posterior: the step's
    posterior state and covariance, and every update's outputs in order."""
    outs = []
    for point in range(z.shape[-2]):
        outs.append(measurement_update(state, covariance, z[..., point, :], R[..., point, :, :], valid[..., point],
                                       measurement, {k: v[..., point, :] for k, v in context.items()}, sigma_points))
        state, covariance = outs[-1]["state"], outs[-1]["covariance"]
    return state, covariance, outs


def mix(probabilities: Tensor, states: Tensor, covariances: Tensor, transition_matrix: Tensor):
    """The IMM's interaction over ``[*B, r, ...]``: ``c̄_j = Σ_i μ_i p_ij``, the mixing
    probabilities ``μ_{i|j} = p_ij μ_i / c̄_j`` and the mixed states ``[*B, r, d]`` and
    covariances ``[*B, r, d, d]`` each mode starts its prediction from."""
    c_bar = probabilities @ transition_matrix
    tiny = torch.finfo(probabilities.dtype).tiny
    mixing = transition_matrix * probabilities.unsqueeze(-1) / c_bar.clamp_min(tiny).unsqueeze(-2)  # μ_{i|j}
    # Elementwise products and sums over i (a few modes): at tens of tracks a third of einsum's time.
    mixed_states = (mixing.unsqueeze(-1) * states.unsqueeze(-2)).sum(-3)
    spread = states.unsqueeze(-2) - mixed_states.unsqueeze(-3)  # [*B, i, j, d]
    outer = covariances.unsqueeze(-3) + spread.unsqueeze(-1) * spread.unsqueeze(-2)
    return c_bar, mixed_states, (mixing[..., None, None] * outer).sum(-4)


def mode_probabilities(log_weights: Tensor, log_likelihood: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Bayes' rule over the modes in the log domain, where ``valid`` (a missed point leaves the
    weights): the new log weights ``[*B, r]`` and the mixture's log-likelihood ``[*B]``
    (``log Σ_j w_j N(ν_j; 0, S_j)``, 0 where not valid)."""
    joint = log_weights + log_likelihood
    mixture = torch.where(valid, torch.logsumexp(joint, -1), 0.0)
    return torch.where(valid[..., None], torch.log_softmax(joint, -1), log_weights), mixture


def combine(weights: Tensor, means: Tensor, covariances: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """Moment matching over the mode axis: ``weights [*B, r]``, ``means [*B, r, d]``,
    ``covariances [*B, r, d, d]`` -> ``Σ w x`` ``[*B, d]`` and ``Σ w (P + (x − x̄)(x − x̄)ᵀ)``
    ``[*B, d, d]`` (None without ``covariances``: the mean alone)."""
    mean = (weights.unsqueeze(-1) * means).sum(-2)
    if covariances is None:
        return mean, None
    spread = means - mean.unsqueeze(-2)
    return mean, symmetrise((weights[..., None, None] * (covariances + spread.unsqueeze(-1) * spread.unsqueeze(-2))).sum(-3))


def combine_measurements(measurement, weights: Tensor, predicted: Tensor,
                         innovation_covariances: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`combine` of the modes' predicted measurements ``[*B, r, n]`` and innovation
    covariances ``[*B, r, n, n]`` with ``weights [*B, r]``, angles taken relative to mode 0's
    prediction (so a spread across ±π averages correctly): the mixture's ``ẑ`` and ``S``."""
    mixture = predicted[..., 0, :] + (weights[..., None] * measurement.residual(predicted, predicted[..., :1, :])).sum(-2)
    spread = measurement.residual(predicted, mixture.unsqueeze(-2))
    outer = innovation_covariances + spread.unsqueeze(-1) * spread.unsqueeze(-2)
    return mixture, (weights[..., None, None] * outer).sum(-3)


def point_information(z: Tensor, R: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A step's points in information form: ``Σ R⁻¹ [*B, n, n]``, ``Σ R⁻¹ z [*B, n]`` over the
    real points (0 where none) and where any point was real."""
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    information = torch.linalg.inv(torch.where(mask[..., None, None], R, eye)) * mask[..., None, None]
    return information.sum(-3), (information @ z.unsqueeze(-1)).sum(-3).squeeze(-1), mask.any(-1)


def fused_measurement(z: Tensor, R: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The information-weighted fusion of a step's points: ``z̄ [*B, n]``, ``R̄ [*B, n, n]`` and
    where any point was real. One linear update with them equals the sequential updates."""
    information, vector, any_point = point_information(z, R, mask)
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    fused_cov = torch.linalg.inv(torch.where(any_point[..., None, None], information, eye))
    return (fused_cov @ vector.unsqueeze(-1)).squeeze(-1), symmetrise(fused_cov), any_point


def fused_update(x: Tensor, P: Tensor, z: Tensor, R: Tensor, valid: Tensor | None = None, likelihood: bool = True
                 ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None, Tensor]:
    """:func:`kalman_update` for ``H = [I₄ 0]`` in its cheapest exact form, for the
    whole-sequence recursions: ``x [..., 6]``, ``P [..., 6, 6]``, ``z [..., 4]``, ``R [..., 4, 4]``,
    ``valid [...]`` (None: everywhere).

    One triangular solve ``L⁻¹ [H P | ν]`` (``S = L Lᵀ``) gives ``U = L⁻¹ H P`` and the whitened
    residual ``w = L⁻¹ ν``: ``x + Uᵀ w``, ``P − Uᵀ U`` (symmetric by construction) and
    ``log N(ν; 0, S)`` from ``|w|²`` and ``L``'s diagonal: the Joseph form's result in exact
    arithmetic, in a third of the operations.

    Returns the new ``x``, ``P``, the residual ``ν``, ``S``, ``log N(ν; 0, S)`` (0 where not valid;
    None without ``likelihood``) and the Cholesky's ``info`` (non-zero where ``S`` failed to
    factor: the caller checks once, not every step).
    """
    if valid is not None:
        R = _padded_R(R, valid)
    S = P[..., :N_OBS, :N_OBS] + R
    cholesky, info = torch.linalg.cholesky_ex(S)
    residual = z - x[..., :N_OBS]
    solved = torch.linalg.solve_triangular(cholesky, torch.cat([P[..., :N_OBS, :], residual.unsqueeze(-1)], -1), upper=False)
    factor, whitened = solved[..., :-1], solved[..., -1]
    new_x = x + (factor.mT @ whitened.unsqueeze(-1)).squeeze(-1)
    new_P = P - factor.mT @ factor
    log_likelihood = None
    if likelihood:
        log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
        log_likelihood = -0.5 * (whitened.square().sum(-1) + log_det + N_OBS * LOG_2PI)
    if valid is None:
        return new_x, new_P, residual, S, log_likelihood, info
    v = valid[..., None]
    return (torch.where(v, new_x, x), torch.where(v[..., None], new_P, P), torch.where(v, residual, 0.0), S,
            None if log_likelihood is None else torch.where(valid, log_likelihood, 0.0), info)
