"""Measurement updates for any :class:`~estimators.measurements.MeasurementModel`, on dense tensors.

* :func:`linearised_update`: the Kalman update with ``H`` the model's Jacobian at the prior,
  ``ẑ = h(x⁻)``: exact for a linear model, the extended Kalman filter (EKF) otherwise.
* :func:`unscented_update`: sigma points of the prior (:class:`SigmaPoints`, van der Merwe's
  scaled set) through ``h``; the unscented Kalman filter's (UKF) update.

Both take one point per track (``[*B]`` batch, any leading dims, differentiable), update
only where ``valid`` and return the same dict: ``state``, ``covariance``, ``predicted``
(``ẑ``), ``residual`` (``ν``, angles wrapped), ``innovation_covariance`` (``S``) and
``log_likelihood`` (``log N(ν; 0, S)``, 0 where not valid).

Example:
    >>> import torch
    >>> from estimators.measurements import Position
    >>> out = linearised_update(torch.zeros(1, 6), torch.eye(6)[None], torch.ones(1, 2), torch.eye(2)[None],
    ...                         torch.ones(1, dtype=torch.bool), Position(), {})
    >>> [round(v, 6) for v in out["state"][0, :2].tolist()]   # prior and measurement of equal weight
    [0.5, 0.5]
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from estimators.measurements import MeasurementModel

LOG_2PI = math.log(2 * math.pi)


def _symmetric(matrix: Tensor) -> Tensor:
    return 0.5 * (matrix + matrix.mT)


def _gaussian_update(state, z, measurement, predicted, cross, innovation_covariance):
    """The shared tail: gain ``K = C S⁻¹`` from the state-measurement cross covariance ``C``,
    the posterior mean and the log-likelihood; Cholesky solves, no inverse."""
    cholesky = torch.linalg.cholesky_ex(innovation_covariance).L
    gain = torch.cholesky_solve(cross.mT, cholesky).mT  # K = C S⁻¹ (S symmetric)
    residual = measurement.residual(z, predicted)
    new_state = state + (gain @ residual.unsqueeze(-1)).squeeze(-1)
    whitened = torch.linalg.solve_triangular(cholesky, residual.unsqueeze(-1), upper=False).squeeze(-1)
    log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
    log_likelihood = -0.5 * (whitened.square().sum(-1) + log_det + measurement.dim * LOG_2PI)
    return gain, residual, new_state, log_likelihood


def _finish(state, covariance, valid, new_state, new_covariance, predicted, residual, innovation_covariance,
            log_likelihood) -> dict:
    v = valid[..., None]
    return {
        "state": torch.where(v, new_state, state),
        "covariance": torch.where(v[..., None], _symmetric(new_covariance), covariance),
        "predicted": predicted,
        "residual": torch.where(v, residual, 0.0),
        "innovation_covariance": innovation_covariance,
        "log_likelihood": torch.where(valid, log_likelihood, 0.0),
    }


def _padded_R(R: Tensor, valid: Tensor) -> Tensor:
    """Padding may hold any R: the identity there keeps every Cholesky (and gradient) finite."""
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    return torch.where(valid[..., None, None], R, eye)


def linearised_update(state: Tensor, covariance: Tensor, z: Tensor, R: Tensor, valid: Tensor,
                      measurement: MeasurementModel, context: dict) -> dict:
    """One (extended) Kalman update: ``H = ∂h/∂x`` at the prior, Joseph-form covariance.

    Args:
        state ``[*B, 6]``, covariance ``[*B, 6, 6]``: the prior of this update.
        z ``[*B, n]``, R ``[*B, n, n]``: the point and its noise; valid ``[*B]`` bool.
        measurement: the model; context: its context entries ``[*B, k]``.
    """
    R = _padded_R(R, valid)
    predicted = measurement.h(state, context)
    H = measurement.jacobian(state, context)
    cross = covariance @ H.mT  # P Hᵀ
    innovation_covariance = _symmetric(H @ cross + R)
    gain, residual, new_state, log_likelihood = _gaussian_update(state, z, measurement, predicted, cross, innovation_covariance)
    identity_minus_kh = torch.eye(state.shape[-1], dtype=state.dtype, device=state.device) - gain @ H
    new_covariance = identity_minus_kh @ covariance @ identity_minus_kh.mT + gain @ R @ gain.mT
    return _finish(state, covariance, valid, new_state, new_covariance, predicted, residual, innovation_covariance,
                   log_likelihood)


class SigmaPoints:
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
        mean = torch.full((2 * n + 1,), 0.5 / scale, dtype=dtype, device=device)
        mean[0] = lam / scale
        cov = mean.clone()
        cov[0] = lam / scale + 1 - self.alpha**2 + self.beta
        return mean, cov

    def points(self, state: Tensor, covariance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The points ``[*B, 2n + 1, n]`` of ``N(state, covariance)`` and the two weights."""
        n = state.shape[-1]
        root = torch.linalg.cholesky_ex(self.scale(n) * covariance).L  # columns are the offsets
        offsets = root.mT
        points = torch.cat([state.unsqueeze(-2), state.unsqueeze(-2) + offsets, state.unsqueeze(-2) - offsets], -2)
        return (points, *self.weights(n, state.dtype, state.device))

    def __repr__(self) -> str:
        return f"SigmaPoints(alpha={self.alpha:g}, beta={self.beta:g}, kappa={self.kappa:g})"


def unscented_mean(measurement: MeasurementModel, values: Tensor, weights: Tensor) -> Tensor:
    """The weighted mean of ``values [*B, k, n]`` over its points, angles taken relative to the
    first point (so a spread across ±π averages correctly)."""
    reference = values[..., 0, :]
    offsets = measurement.residual(values, reference.unsqueeze(-2))
    return reference + (weights[:, None] * offsets).sum(-2)


def unscented_update(state: Tensor, covariance: Tensor, z: Tensor, R: Tensor, valid: Tensor,
                     measurement: MeasurementModel, context: dict, sigma_points: SigmaPoints) -> dict:
    """One unscented Kalman update: sigma points of the prior through ``h``.

    ``ẑ = Σ wᵐ h(χᵢ)``, ``S = Σ wᶜ (h(χᵢ) − ẑ)(…)ᵀ + R``, ``C = Σ wᶜ (χᵢ − x)(h(χᵢ) − ẑ)ᵀ``,
    ``K = C S⁻¹``, ``P⁺ = P − K S Kᵀ``. The points are drawn from this update's prior (the
    previous update's posterior for a step's later points). Arguments as in
    :func:`linearised_update`.
    """
    R = _padded_R(R, valid)
    points, mean_weights, cov_weights = sigma_points.points(state, covariance)
    point_context = {k: v.unsqueeze(-2).expand(*points.shape[:-1], v.shape[-1]) for k, v in context.items()}
    values = measurement.h(points, point_context)
    predicted = unscented_mean(measurement, values, mean_weights)
    spread = measurement.residual(values, predicted.unsqueeze(-2))
    deviation = points - state.unsqueeze(-2)
    weighted = cov_weights[:, None] * spread
    innovation_covariance = _symmetric(weighted.mT @ spread + R)
    cross = (cov_weights[:, None] * deviation).mT @ spread
    gain, residual, new_state, log_likelihood = _gaussian_update(state, z, measurement, predicted, cross, innovation_covariance)
    new_covariance = covariance - gain @ innovation_covariance @ gain.mT
    return _finish(state, covariance, valid, new_state, new_covariance, predicted, residual, innovation_covariance,
                   log_likelihood)


def measurement_update(state, covariance, z, R, valid, measurement, context, sigma_points: SigmaPoints | None = None):
    """:func:`unscented_update` with ``sigma_points``, else :func:`linearised_update`."""
    if sigma_points is None:
        return linearised_update(state, covariance, z, R, valid, measurement, context)
    return unscented_update(state, covariance, z, R, valid, measurement, context, sigma_points)
