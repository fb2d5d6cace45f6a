"""The Kalman filter: functional predict/update on plain tensors, and the schema module.

``H = [I₄ 0]`` is a selection, so ``HPHᵀ`` and ``PHᵀ`` are slices of ``P`` and the Joseph
form ``(I-KH)P(I-KH)ᵀ + KRKᵀ`` is computed with 6x4 products instead of 6x6 ones. Every
function is batched over any leading dims and differentiable.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from estimators import keys
from estimators.base import Estimator
from estimators.motion import ConstantAcceleration, MotionModel

N_OBS = keys.MEASUREMENT_DIM
LOG_2PI = math.log(2 * math.pi)


def symmetrise(matrix: Tensor) -> Tensor:
    return 0.5 * (matrix + matrix.mT)


def predict(state: Tensor, covariance: Tensor, transition: Tensor, process_noise: Tensor) -> tuple[Tensor, Tensor]:
    """``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q`` (symmetrised)."""
    state = (transition @ state.unsqueeze(-1)).squeeze(-1)
    covariance = symmetrise(transition @ covariance @ transition.mT + process_noise)
    return state, covariance


def update(state: Tensor, covariance: Tensor, z: Tensor, R: Tensor, valid: Tensor) -> dict[str, Tensor]:
    """One measurement update with one 4-D point per track, where ``valid``.

    Args:
        state: ``[*B, 6]``; covariance: ``[*B, 6, 6]``.
        z: ``[*B, 4]``; R: ``[*B, 4, 4]`` symmetric positive definite where valid.
        valid: ``[*B]`` bool; elsewhere state and covariance pass through unchanged.

    Returns:
        dict with ``state``, ``covariance`` (Joseph form, symmetrised), ``residual`` ν,
        ``innovation_covariance`` S and ``log_likelihood`` log N(ν; 0, S) (0 where not valid).
    """
    eye = torch.eye(N_OBS, dtype=R.dtype, device=R.device)
    R = torch.where(valid[..., None, None], R, eye)  # keep the Cholesky finite at padding
    innovation_covariance = symmetrise(covariance[..., :N_OBS, :N_OBS] + R)
    cholesky = torch.linalg.cholesky_ex(innovation_covariance).L
    cross = covariance[..., :, :N_OBS]  # P Hᵀ
    gain = torch.cholesky_solve(cross.mT, cholesky).mT  # K = P Hᵀ S⁻¹, no inverse
    residual = z - state[..., :N_OBS]
    new_state = state + (gain @ residual.unsqueeze(-1)).squeeze(-1)
    # Joseph form with A = I - K H: A P = P - K P[:4, :], then (A P) Aᵀ = AP - AP[:, :4] Kᵀ.
    a_cov = covariance - gain @ covariance[..., :N_OBS, :]
    new_covariance = symmetrise(a_cov - a_cov[..., :, :N_OBS] @ gain.mT + gain @ R @ gain.mT)
    whitened = torch.linalg.solve_triangular(cholesky, residual.unsqueeze(-1), upper=False).squeeze(-1)
    log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
    log_likelihood = -0.5 * (whitened.square().sum(-1) + log_det + N_OBS * LOG_2PI)
    keep = valid[..., None]
    return {
        "state": torch.where(keep, new_state, state),
        "covariance": torch.where(keep[..., None], new_covariance, covariance),
        "residual": torch.where(keep, residual, torch.zeros_like(residual)),
        "innovation_covariance": innovation_covariance,
        "log_likelihood": torch.where(valid, log_likelihood, torch.zeros_like(log_likelihood)),
    }


def initial_estimate(z: Tensor, R: Tensor, mask: Tensor, acceleration_variance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Start a track from its first real point: ``x = (z, 0, 0)``, ``P = diag(R, σ_a² I₂)``.

    The remaining points of the step are then sequential updates, which gives the exact
    posterior under a flat prior on position and velocity.

    Returns:
        ``state [*B, 6]``, ``covariance [*B, 6, 6]`` and ``used [*B, P]``, true at the point
        consumed by the initialisation.
    """
    first = mask.to(torch.int8).argmax(-1)  # index of the first real point
    used = torch.nn.functional.one_hot(first, mask.shape[-1]).bool() & mask
    z0 = torch.take_along_dim(z, first[..., None, None], dim=-2).squeeze(-2)
    R0 = torch.take_along_dim(R, first[..., None, None, None], dim=-3).squeeze(-3)
    batch = z.shape[:-2]
    state = torch.cat([z0, z0.new_zeros(*batch, 2)], dim=-1)
    covariance = z.new_zeros(*batch, 6, 6)
    covariance[..., :N_OBS, :N_OBS] = R0
    covariance[..., 4, 4] = acceleration_variance
    covariance[..., 5, 5] = acceleration_variance
    return state, covariance, used


class KalmanFilter(Estimator):
    """Linear Kalman filter over the 6-D state with an injected motion model.

    Per step: on ``is_init`` start from the first real point (:func:`initial_estimate`),
    otherwise predict with ``F(dt)``, ``Q(dt)``; then one sequential update per remaining
    real point (Joseph form, Cholesky solves). A step with no real point is a pure
    prediction. Writes the prior, posterior and innovation keys of the schema.

    Args:
        motion: the motion model (default: :class:`~estimators.motion.ConstantAcceleration`).
        initial_acceleration_std: prior std of the acceleration at a track's start (m/s²).
        validate: check each step's inputs.
        float64_fallback: see :class:`~estimators.base.Estimator`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from estimators import KalmanFilter, keys
        >>> kf = KalmanFilter()
        >>> td = TensorDict({
        ...     keys.MEASUREMENT_Z: torch.zeros(5, 2, 4),
        ...     keys.MEASUREMENT_R: torch.eye(4).expand(5, 2, 4, 4),
        ...     keys.MEASUREMENT_MASK: torch.ones(5, 2, dtype=torch.bool),
        ...     keys.DT: torch.zeros(5),
        ...     keys.IS_INIT: torch.ones(5, 1, dtype=torch.bool)}, batch_size=[5])
        >>> kf(td)[keys.POSTERIOR_COVARIANCE][0, 0, 0].item()   # two fused points of variance 1
        0.5
    """

    state_keys = (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE)

    def __init__(
        self,
        motion: MotionModel | None = None,
        initial_acceleration_std: float = 3.0,
        validate: bool = True,
        float64_fallback: bool = True,
    ) -> None:
        super().__init__(validate=validate, float64_fallback=float64_fallback)
        self.motion = motion if motion is not None else ConstantAcceleration()
        if not initial_acceleration_std > 0:
            raise ValueError(f"initial_acceleration_std must be positive, got {initial_acceleration_std}")
        self.initial_acceleration_std = float(initial_acceleration_std)

    def step(self, z, R, mask, dt, is_init, state):
        init_state, init_cov, used = initial_estimate(z, R, mask, self.initial_acceleration_std**2)
        if keys.POSTERIOR_STATE in state:
            safe_dt = torch.where(is_init, torch.ones_like(dt), dt)  # dt of a new track is meaningless
            pred_state, pred_cov = predict(state[keys.POSTERIOR_STATE], state[keys.POSTERIOR_COVARIANCE], *self.motion(safe_dt))
            prior_state = torch.where(is_init[..., None], init_state, pred_state)
            prior_cov = torch.where(is_init[..., None, None], init_cov, pred_cov)
        else:
            prior_state, prior_cov = init_state, init_cov
        updates = mask & ~(used & is_init[..., None])
        x, P = prior_state, prior_cov
        residuals, covariances, log_likelihoods = [], [], []
        for point in range(z.shape[-2]):
            out = update(x, P, z[..., point, :], R[..., point, :, :], updates[..., point])
            x, P = out["state"], out["covariance"]
            residuals.append(out["residual"])
            covariances.append(out["innovation_covariance"])
            log_likelihoods.append(out["log_likelihood"])
        return {
            keys.PRIOR_STATE: prior_state,
            keys.PRIOR_COVARIANCE: prior_cov,
            keys.POSTERIOR_STATE: x,
            keys.POSTERIOR_COVARIANCE: P,
            keys.POSTERIOR_COVARIANCE_KNOWN: torch.ones_like(P, dtype=torch.bool),
            keys.INNOVATION_RESIDUAL: torch.stack(residuals, -2),
            keys.INNOVATION_COVARIANCE: torch.stack(covariances, -3),
            keys.INNOVATION_LOG_LIKELIHOOD: torch.stack(log_likelihoods, -1),
            keys.INNOVATION_MASK: updates,
        }
