"""The oracle: a Kalman filter told the true manoeuvre, a floor to read the others against.

It knows what no real filter can, the target's true acceleration at every step (the
simulator's manoeuvre program: speeding up, braking, turning), and uses it as a known input
to a constant-velocity model; measurement noise and R are the same as everyone else's. What
remains for it to estimate is position and velocity from the same radar points, so its
errors are those the measurements themselves impose. It needs ground-truth acceleration
(``("target", "state")[..., 4:6]`` known), which only simulated data have.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchrl.data import Unbounded

from estimators import dense, keys
from estimators import equations as eq
from estimators.kalman import KalmanFilter
from estimators.motion import ConstantVelocity

ORACLE_ACCELERATION = keys.ORACLE_ACCELERATION

class OracleFilter(KalmanFilter):
    """Kalman filter with the true acceleration as a known input (reads the targets).

    Prediction integrates the true acceleration over the step (trapezoid of the previous and
    current step's values): ``p += v dt + ā dt²/2``, ``v += ā dt``, ``a = a_true``. The
    residual process noise (the trapezoid's error between samples) is DWNA with
    ``residual_std``.

    Args:
        residual_std: std of the per-step acceleration the known input misses (m/s²).
        validate, float64_fallback, compile: see :class:`~estimators.base.Estimator`.

    Example:
        >>> from estimators import rollout
        >>> from estimators.testing import random_sequence
        >>> out = rollout(OracleFilter(), random_sequence(batch=2, steps=5))
        >>> out["posterior", "state"].shape
        torch.Size([2, 5, 6])
    """

    state_keys = (*KalmanFilter.state_keys, ORACLE_ACCELERATION)
    extra_in_keys = (keys.TARGET_STATE, keys.TARGET_MASK)

    def __init__(self, residual_std: float = 0.1, validate: bool = True, float64_fallback: bool = True,
                 compile: bool = False) -> None:
        super().__init__(motion=ConstantVelocity(noise_std=residual_std), initial_acceleration_std=residual_std,
                         validate=validate, float64_fallback=float64_fallback, compile=compile)

    @staticmethod
    def _true_acceleration(state: dict) -> Tensor:
        target_mask = state[keys.TARGET_MASK]
        known = target_mask[..., keys.ACCELERATION].all(-1)
        padded = ~target_mask.any(-1)  # a padded step knows nothing, and is a pure prediction nobody scores
        # Checked eagerly; a traced program (estimators.export) leaves data checks outside.
        if not torch.compiler.is_compiling() and not bool((known | padded).all()):
            raise ValueError(f"key {keys.TARGET_MASK!r}: the oracle needs the true acceleration at every step "
                             "(simulated ground truth); some steps do not have it")
        return torch.where(known[..., None], state[keys.TARGET_STATE][..., keys.ACCELERATION], 0.0)

    def state_spec(self, batch_shape, dtype, device):
        return {ORACLE_ACCELERATION: Unbounded(shape=(*batch_shape, 2), dtype=dtype, device=device)}

    def initial_moments(self, z, R, mask, state, context):
        x, P, used = super().initial_moments(z, R, mask, state, context)
        return torch.cat([x[..., :4], self._true_acceleration(state)], -1), P, used

    def predicted_moments(self, state: dict, dt: Tensor):
        now = self._true_acceleration(state)
        mean = 0.5 * (state[ORACLE_ACCELERATION] + now)
        step = dt[..., None]
        control = torch.cat([0.5 * step * step * mean, step * mean, now], -1)  # (x, y, vx, vy, ax, ay)
        return eq.predict(state[keys.POSTERIOR_STATE], state[keys.POSTERIOR_COVARIANCE], self.motion.transition(dt),
                          self.motion.process_noise(dt), control)

    known_input = True  # the recursion operator takes none: its whole sequence runs in torch

    def differentiable_sequence(self, z, R, mask, dt, is_init, carry, wanted=None, extras=None, operator=False):
        """The whole sequence on the Kalman filter's recursion (:func:`~estimators.dense.run_kf`), the true acceleration a known
        input: ``F x + c`` with ``c`` the trapezoid's position and velocity increments and the
        acceleration itself (CV's ``F`` zeroes it), the same prediction as :meth:`predicted_moments`."""
        now = self._true_acceleration(extras)  # [N, T, 2]
        before = carry.get(ORACLE_ACCELERATION, now[:, 0])[:, None]  # a new track's first step predicts nothing
        mean = 0.5 * (torch.cat([before, now[:, :-1]], 1) + now)
        step = dt[..., None]
        control = torch.stack([0.5 * step * step * mean, step * mean, now], -2).flatten(-2)  # (x, y, vx, vy, ax, ay)
        out = dense.run_kf(self.motion, z, R, mask, dt, is_init, self.initial_acceleration_std**2, carry, wanted,
                           control=control, start_acceleration=now)
        out[ORACLE_ACCELERATION] = now
        return out

    def step(self, z, R, mask, dt, is_init, state):
        out = super().step(z, R, mask, dt, is_init, state)
        out[ORACLE_ACCELERATION] = self._true_acceleration(state)
        return out


OracleFilter.whole_sequence_class = OracleFilter
