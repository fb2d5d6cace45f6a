"""The covariances a Kalman gain implies, given ``R`` (docs/design.md, "Covariance implied by the gain").

KalmanNet outputs a gain ``K`` but no covariance. With ``H = [I₄ 0]`` and ``R`` known, the
Kalman relations ``K = P⁻Hᵀ S⁻¹`` and ``S = HP⁻Hᵀ + R`` can be solved for everything that
touches the observed states:

* innovation covariance ``S = (I − HK)⁻¹ R`` (so ``S⁻¹ = R⁻¹(I − HK)``: NIS is cheap);
* prior observed block ``HP⁻Hᵀ = S − R`` and prior cross block ``P⁻Hᵀ = K S``;
* posterior observed block ``HP⁺Hᵀ = HKR`` and acceleration–observed cross block
  ``K[4:6] R``.

The acceleration block ``P_aa`` cannot be recovered from ``K`` and ``R``. It is filled with
NaN (:data:`UNKNOWN`) and marked False in the known-entries mask, so that code which forgets
the mask gets NaN rather than a plausible-looking number.

For the optimal gain every formula is exact (tested against the Kalman filter to 1e-10 in
float64). A learned gain can make ``S`` or ``HKR`` asymmetric or indefinite: both are
symmetrised, and their positive definiteness is reported per track, never assumed.

Example:
    >>> import torch
    >>> from estimators.implied_covariance import implied_covariance
    >>> R = torch.eye(4, dtype=torch.float64)
    >>> K = torch.zeros(6, 4, dtype=torch.float64)
    >>> K[:4] = 0.5 * torch.eye(4)          # the optimal gain when HP⁻Hᵀ = R
    >>> out = implied_covariance(K, R)
    >>> out.innovation_covariance[0, 0].item(), out.posterior_observed[0, 0].item()
    (2.0, 0.5)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from estimators import keys
from estimators.equations import symmetrise

N_OBS = keys.MEASUREMENT_DIM
N_STATE = keys.STATE_DIM
UNKNOWN = math.nan  # the value of every entry an estimator cannot know
LOG_2PI = math.log(2 * math.pi)


def cholesky_checked(matrix: Tensor) -> tuple[Tensor, Tensor]:
    """``(L, valid)`` for ``[*B, d, d]``: valid where finite and positive definite; ``L = I`` elsewhere.

    The factor is checked (LAPACK's info and a finite diagonal) instead of the input, which
    saves a pass over every matrix; NaN input simply fails.
    """
    factor = torch.linalg.cholesky_ex(matrix)
    valid = (factor.info == 0) & torch.isfinite(torch.diagonal(factor.L, dim1=-2, dim2=-1)).all(-1)
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    return torch.where(valid[..., None, None], factor.L, eye), valid


def is_positive_definite(matrix: Tensor) -> Tensor:
    """``[*B, d, d] -> [*B]`` bool: finite and Cholesky-factorisable."""
    return cholesky_checked(matrix)[1]


class ImpliedCovariance(NamedTuple):
    """What a gain implies; every matrix symmetrised where it should be symmetric.

    Attributes:
        innovation_covariance: ``S = (I − HK)⁻¹R``, ``[*B, 4, 4]``.
        prior_observed: ``HP⁻Hᵀ = S − R``, ``[*B, 4, 4]``.
        prior_cross: ``P⁻[4:6, :4] = (KS)[4:6]``, ``[*B, 2, 4]``.
        posterior_observed: ``HP⁺Hᵀ = HKR``, ``[*B, 4, 4]``.
        posterior_cross: ``P⁺[4:6, :4] = K[4:6]R``, ``[*B, 2, 4]``.
        innovation_valid: ``[*B]`` bool, ``S`` positive definite (and ``I − HK`` invertible).
        posterior_valid: ``[*B]`` bool, ``HKR`` positive definite.
        innovation_cholesky: the Cholesky factor of ``S`` where valid, ``I`` elsewhere.
    """

    innovation_covariance: Tensor
    prior_observed: Tensor
    prior_cross: Tensor
    posterior_observed: Tensor
    posterior_cross: Tensor
    innovation_valid: Tensor
    posterior_valid: Tensor
    innovation_cholesky: Tensor


def implied_covariance(gain: Tensor, R: Tensor) -> ImpliedCovariance:
    """The covariances implied by ``gain`` ``[*B, 6, 4]`` for measurement covariance ``R`` ``[*B, 4, 4]``.

    Differentiable; batched over any leading dims. Where ``I − HK`` is singular the
    innovation and prior blocks are NaN and ``innovation_valid`` is False.
    """
    observed_gain, acceleration_gain = gain[..., :N_OBS, :], gain[..., N_OBS:, :]
    eye = torch.eye(N_OBS, dtype=gain.dtype, device=gain.device)
    solved = torch.linalg.solve_ex(eye - observed_gain, R)
    invertible = solved.info == 0
    innovation_covariance = symmetrise(torch.where(invertible[..., None, None], solved.result, math.nan))
    innovation_cholesky, innovation_valid = cholesky_checked(innovation_covariance)
    posterior_observed = symmetrise(observed_gain @ R)
    return ImpliedCovariance(
        innovation_covariance=innovation_covariance,
        prior_observed=symmetrise(innovation_covariance - R),
        prior_cross=acceleration_gain @ innovation_covariance,
        posterior_observed=posterior_observed,
        posterior_cross=acceleration_gain @ R,
        innovation_valid=invertible & innovation_valid,
        posterior_valid=is_positive_definite(posterior_observed),
        innovation_cholesky=innovation_cholesky,
    )


def assemble_covariance(observed: Tensor, cross: Tensor) -> Tensor:
    """A ``[*B, 6, 6]`` covariance from its observed block and acceleration–observed cross block;
    the acceleration block is :data:`UNKNOWN` (NaN), see :func:`known_entries`."""
    batch = observed.shape[:-2]
    top = torch.cat([observed, cross.mT], dim=-1)
    bottom = torch.cat([cross, torch.full((*batch, N_STATE - N_OBS, N_STATE - N_OBS), UNKNOWN, dtype=observed.dtype, device=observed.device)], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def known_entries(known: Tensor) -> Tensor:
    """``[*B]`` bool -> ``[*B, 6, 6]``: every entry but the acceleration block where ``known``
    (the covariance was implied by a gain or is a restart's), none elsewhere."""
    pattern = torch.ones(N_STATE, N_STATE, dtype=torch.bool, device=known.device)
    pattern[N_OBS:, N_OBS:] = False
    return pattern & known[..., None, None]


def gaussian_log_likelihood(residual: Tensor, covariance: Tensor) -> tuple[Tensor, Tensor]:
    """``log N(ν; 0, S)`` for ``residual [*B, 4]``, ``covariance [*B, 4, 4]``.

    Returns:
        ``(log_likelihood, valid)``: NaN where ``S`` is not positive definite (``valid`` False).
    """
    cholesky, valid = cholesky_checked(covariance)
    return log_likelihood_from_cholesky(residual, cholesky, valid), valid


def log_likelihood_from_cholesky(residual: Tensor, cholesky: Tensor, valid: Tensor) -> Tensor:
    """``log N(ν; 0, LLᵀ)``, NaN where not ``valid`` (``cholesky`` must be finite there, e.g. I)."""
    whitened = torch.linalg.solve_triangular(cholesky, residual.unsqueeze(-1), upper=False).squeeze(-1)
    log_det = 2 * torch.log(torch.diagonal(cholesky, dim1=-2, dim2=-1)).sum(-1)
    log_likelihood = -0.5 * (whitened.square().sum(-1) + log_det + cholesky.shape[-1] * LOG_2PI)
    return torch.where(valid, log_likelihood, math.nan)


def normalised_innovation_squared(residual: Tensor, gain: Tensor, R: Tensor) -> Tensor:
    """NIS ``νᵀS⁻¹ν`` with ``S⁻¹ = R⁻¹(I − HK)``: no inverse of ``S`` needed.

    Only the symmetric part of ``S⁻¹`` matters for a quadratic form, so this equals the NIS
    under the symmetrised ``S`` only when ``(I − HK)⁻¹R`` is symmetric (always for the
    optimal gain).
    """
    eye = torch.eye(N_OBS, dtype=gain.dtype, device=gain.device)
    projected = ((eye - gain[..., :N_OBS, :]) @ residual.unsqueeze(-1))
    return (residual.unsqueeze(-2) @ torch.linalg.solve(R, projected)).squeeze(-1).squeeze(-1)
