"""The Kalman filter (an EKF with a nonlinear measurement model) and its unscented variant.

The step reads top to bottom in :meth:`KalmanFilter.step`: a track starts or is predicted,
then each of the step's points updates it in turn; the equations are those of
:mod:`estimators.equations`. Every function is batched over any leading dims and
differentiable.
"""

from __future__ import annotations

import torch
from torch import Tensor

from estimators import backends, dense, keys
from estimators.ops import filters
from estimators import equations as eq
from estimators.base import Estimator
from estimators.equations import SigmaPoints, initial_estimate  # noqa: F401  (importable from here)
from estimators.measurements import MeasurementModel, PositionVelocity
from estimators.motion import ConstantAcceleration, MotionModel


def schema_outputs(prior_state, prior_cov, posterior_state, posterior_cov, residuals, innovation_covs,
                   log_likelihoods, updates) -> dict:
    """The shared output keys of a Gaussian filter that knows its whole covariance; the
    per-update lists (one tensor per point) are stacked along the point axis."""
    return {
        keys.PRIOR_STATE: prior_state,
        keys.PRIOR_COVARIANCE: prior_cov,
        keys.POSTERIOR_STATE: posterior_state,
        keys.POSTERIOR_COVARIANCE: posterior_cov,
        keys.POSTERIOR_COVARIANCE_KNOWN: torch.ones_like(posterior_cov, dtype=torch.bool),
        keys.INNOVATION_RESIDUAL: torch.stack(residuals, -2),
        keys.INNOVATION_COVARIANCE: torch.stack(innovation_covs, -3),
        keys.INNOVATION_LOG_LIKELIHOOD: torch.stack(log_likelihoods, -1),
        keys.INNOVATION_MASK: updates,
    }


def checked_initial_acceleration_std(value: float) -> float:
    """The prior acceleration std of a track's start, which must be positive (m/s²)."""
    if not value > 0:
        raise ValueError(f"initial_acceleration_std must be positive, got {value}")
    return float(value)


class KalmanFilter(Estimator):
    """Kalman filter over the 6-D state with injected motion and measurement models.

    Per step: on ``is_init`` start from the first real point (:func:`initial_estimate`),
    otherwise predict with ``F(dt)``, ``Q(dt)``; then one sequential update per remaining
    real point (Joseph form, Cholesky solves). A step with no real point is a pure
    prediction. Writes the prior, posterior and innovation keys of the schema. With a
    nonlinear measurement model (e.g. :class:`~estimators.measurements.RadarDetection`) the
    update is linearised at each update's prior: an extended Kalman filter.

    Args:
        motion: the motion model (default: :class:`~estimators.motion.ConstantAcceleration`).
        measurement: the measurement model (default:
            :class:`~estimators.measurements.PositionVelocity`, ``z = (x, y, vx, vy)``, the
            one the fused kernels compute); its context keys become inputs.
        initial_acceleration_std: prior std of the acceleration at a track's start (m/s²).
        validate: check each step's inputs.
        float64_fallback, compile, native: see :class:`~estimators.base.Estimator`.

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
        measurement: MeasurementModel | None = None,
        initial_acceleration_std: float = 3.0,
        validate: bool = True,
        float64_fallback: bool = True,
        compile: bool = False,
        native: bool = True,
    ) -> None:
        super().__init__(validate=validate, float64_fallback=float64_fallback, compile=compile, native=native)
        self.motion = motion if motion is not None else ConstantAcceleration()
        self.set_measurement(measurement if measurement is not None else PositionVelocity())
        self.initial_acceleration_std = checked_initial_acceleration_std(initial_acceleration_std)

    # The unscented filter's sigma points; None: the (extended) Kalman update.
    sigma_points: SigmaPoints | None = None

    def fast_paths_apply(self) -> bool:
        """Whether the kernels and the whole-sequence form compute this filter's update: the
        default measurement model, linear updates."""
        return self.sigma_points is None and backends.implementation(self.measurement) is PositionVelocity

    def initial_moments(self, z, R, mask, state: dict, context: dict) -> tuple[Tensor, Tensor, Tensor]:
        """A track's start and the point it consumed (:func:`~estimators.equations.initial_estimate`)."""
        return initial_estimate(z, R, mask, self.initial_acceleration_std**2, self.measurement, context)

    def predicted_moments(self, state: dict, dt: Tensor) -> tuple[Tensor, Tensor]:
        """The prior from the previous posterior with the motion model's ``F(dt)``, ``Q(dt)``."""
        return eq.predict(state[keys.POSTERIOR_STATE], state[keys.POSTERIOR_COVARIANCE], self.motion.transition(dt),
                          self.motion.process_noise(dt))

    # What runs it (estimators.backends decides): the step and sequence kernels, the
    # whole-sequence form of estimators.dense.
    step_kernel = sequence_kernel = True

    def kernel_components(self):
        """The models the kernels also compute, and the tensors the step reads beyond its
        parameters; None where they do not compute this filter (another measurement model, UKF)."""
        return ([self.motion, self.measurement], self.motion.tensors()) if self.fast_paths_apply() else None

    def native_step(self, inputs, state):
        return filters.run_step([self.motion], *inputs, self.initial_acceleration_std**2, self.float64_fallback, state)

    def native_sequence(self, inputs, carry, wanted=None):
        return filters.run_sequence([self.motion], *inputs, self.initial_acceleration_std**2, self.float64_fallback, carry,
                                    wanted=wanted)

    def differentiable_sequence(self, z, R, mask, dt, is_init, carry, wanted=None, extras=None, operator=False):
        return dense.run_kf(self.motion, z, R, mask, dt, is_init, self.initial_acceleration_std**2, carry, wanted,
                            native=operator)

    def step(self, z, R, mask, dt, is_init, state):
        context = {k: state[k] for k in self.measurement.context_keys}
        x, P, used = self.initial_moments(z, R, mask, state, context)
        if keys.POSTERIOR_STATE in state:
            safe_dt = torch.where(is_init, 1.0, dt)  # a new track's dt is meaningless
            predicted_x, predicted_P = self.predicted_moments(state, safe_dt)
            starts = is_init[..., None]
            x, P = torch.where(starts, x, predicted_x), torch.where(starts[..., None], P, predicted_P)
        return self.update(x, P, z, R, mask & ~(used & is_init[..., None]), context)

    def update(self, state: Tensor, covariance: Tensor, z: Tensor, R: Tensor, updates: Tensor, context: dict) -> dict:
        """The step's second half on its own: from the prior ``state [*B, 6]``, ``covariance
        [*B, 6, 6]``, each point where ``updates [*B, P]`` in turn (``z [*B, P, n]``, ``R``,
        ``context`` entries ``[*B, P, k]``); the schema's outputs. A tracker calls it after
        gating on the prior, without predicting again."""
        posterior, posterior_cov, outs = eq.sequential_updates(state, covariance, z, R, updates, self.measurement, context,
                                                               self.sigma_points)
        return schema_outputs(state, covariance, posterior, posterior_cov, [o["residual"] for o in outs],
                              [o["innovation_covariance"] for o in outs], [o["log_likelihood"] for o in outs], updates)


class UnscentedKalmanFilter(KalmanFilter):
    """Unscented Kalman filter: the update propagates sigma points of the prior through ``h``.

    The motion models are linear, so the prediction is the Kalman filter's (the unscented
    transform of a linear map is exact); each sequential update draws
    :class:`~estimators.equations.SigmaPoints` from its own prior. Same schema and arguments
    as :class:`KalmanFilter`, plus the sigma points' parameters.

    Args:
        motion, measurement, initial_acceleration_std, validate, float64_fallback, compile:
            as in :class:`KalmanFilter`.
        alpha, beta, kappa: van der Merwe's scaled sigma points (as filterpy's
            ``MerweScaledSigmaPoints``).

    Example:
        >>> from estimators import UnscentedKalmanFilter, rollout
        >>> from estimators.measurements import RadarDetection
        >>> from estimators.testing import random_radar_sequence
        >>> ukf = UnscentedKalmanFilter(measurement=RadarDetection())
        >>> rollout(ukf, random_radar_sequence(batch=3, steps=10))["posterior", "state"].shape
        torch.Size([3, 10, 6])
    """

    def __init__(
        self,
        motion: MotionModel | None = None,
        measurement: MeasurementModel | None = None,
        alpha: float = 0.5,
        beta: float = 2.0,
        kappa: float = 0.0,
        initial_acceleration_std: float = 3.0,
        validate: bool = True,
        float64_fallback: bool = True,
        compile: bool = False,
    ) -> None:
        super().__init__(motion, measurement, initial_acceleration_std, validate, float64_fallback, compile, native=False)
        self.sigma_points = SigmaPoints(alpha, beta, kappa)

    def extra_repr(self) -> str:
        return repr(self.sigma_points)


# The kernel (estimators/kernels/filters.cpp) and the whole-sequence form (estimators/dense.py) compute these equations.
backends.register(KalmanFilter, ("step", "update", "initial_moments", "predicted_moments"))
KalmanFilter.whole_sequence_class = KalmanFilter
