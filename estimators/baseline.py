"""The measurement itself as an estimate: the row every filter must beat.

A filter that is worth running is more accurate than the measurements it is fed. This
"estimator" reports each step's points fused into one measurement (their information-
weighted mean and its covariance, :func:`~estimators.equations.fused_measurement`), with no
motion model at all; for the paper's protocol that is the cluster's mean detection and its
Doppler velocity. A step without points holds the last one. It cannot know an
acceleration and says so (NaN, not known).
"""

from __future__ import annotations

import math

import torch

from estimators import keys
from estimators.base import Estimator
from estimators.kalman import schema_outputs
from estimators.equations import fused_measurement


class MeasurementBaseline(Estimator):
    """Each step's fused measurement as the posterior (position and velocity; no acceleration).

    Args:
        validate: check each step's inputs.

    Example:
        >>> from estimators import rollout
        >>> from estimators.testing import random_sequence
        >>> out = rollout(MeasurementBaseline(), random_sequence(batch=2, steps=5))
        >>> bool(out["posterior", "covariance_known"][..., 4:, 4:].any())
        False
    """

    state_keys = (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE)

    def __init__(self, validate: bool = True) -> None:
        super().__init__(validate=validate, float64_fallback=False, native=False)

    def step(self, z, R, mask, dt, is_init, state):
        batch = z.shape[:-2]
        # In float64: inverting each point's R (condition up to ~1e6 in the velocity block) in
        # float32 moved the measurement row's NEES by a fifth between float32 and float64 runs.
        fused_z, fused_R, any_point = (t.to(z.dtype) if t.is_floating_point() else t
                                       for t in fused_measurement(z.double(), R.double(), mask))
        state_now = torch.cat([fused_z, torch.full((*batch, 2), math.nan, dtype=z.dtype, device=z.device)], -1)
        covariance_now = torch.full((*batch, 6, 6), math.nan, dtype=z.dtype, device=z.device)
        covariance_now[..., :4, :4] = fused_R
        covariance_now[..., :4, 4:] = covariance_now[..., 4:, :4] = 0.0
        previous_state = state.get(keys.POSTERIOR_STATE, state_now)
        previous_cov = state.get(keys.POSTERIOR_COVARIANCE, covariance_now)
        held = ~any_point & ~is_init
        posterior_state = torch.where(held[..., None], previous_state, state_now)
        posterior_cov = torch.where(held[..., None, None], previous_cov, covariance_now)
        n_points = z.shape[-2]
        out = schema_outputs(previous_state, previous_cov, posterior_state, posterior_cov,
                             [torch.zeros_like(z[..., 0, :])] * n_points, [torch.zeros_like(R[..., 0, :, :])] * n_points,
                             [torch.zeros_like(dt)] * n_points, torch.zeros_like(mask))
        known = torch.ones((6, 6), dtype=torch.bool, device=z.device)
        known[4:, 4:] = False
        out[keys.POSTERIOR_COVARIANCE_KNOWN] = known.expand(*batch, 6, 6)
        return out
