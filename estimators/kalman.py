"""The Kalman filter: functional predict/update on batched entries, and the schema module.

The hot path works on :mod:`estimators.linalg` entries (a 6x6 matrix is 36 tensors of
shape ``[*B]``), so ``H = [I₄ 0]`` being a selection, the zeros of ``F`` and ``Q`` and the
symmetry of every covariance cost nothing, and each operation is elementwise over the
tracks. Every function is batched over any leading dims and differentiable.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from estimators import backends, dense, keys, native, scan
from estimators import linalg as la
from estimators.base import Estimator
from estimators.initial import initial_estimate  # shared with dense.py and scan.py; importable from here
from estimators.measurements import MeasurementModel, PositionVelocity
from estimators.motion import ConstantAcceleration, MotionModel
from estimators.updates import SigmaPoints, measurement_update

N_OBS = keys.MEASUREMENT_DIM
LOG_2PI = math.log(2 * math.pi)


def predict_entries(state: la.Vector, covariance: la.Matrix, transition: la.Matrix, process_noise: la.Matrix):
    """``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q`` on entries (exactly symmetric)."""
    return la.matvec(transition, state), la.madd(la.sandwich(transition, covariance), process_noise)


def update_entries(state: la.Vector, covariance: la.Matrix, z: la.Vector, R: la.Matrix, valid: Tensor) -> dict:
    """One measurement update with one 4-D point per track, where ``valid``; on entries.

    Args:
        state: 6 entries; covariance: 6x6 entries (symmetric).
        z: 4 entries; R: 4x4 entries, symmetric positive definite where valid.
        valid: ``[*B]`` bool; elsewhere state and covariance pass through unchanged.

    Returns:
        dict with ``state``, ``covariance`` (Joseph form ``(I-KH)P(I-KH)ᵀ + KRKᵀ``),
        ``residual`` ν, ``innovation_covariance`` S (entries) and ``log_likelihood``
        log N(ν; 0, S) as a tensor (0 where not valid).
    """
    # Padding may hold any R: make it the identity so the Cholesky (and its gradient) stays finite.
    R = [[torch.where(valid, R[i][j], float(i == j)) for j in range(N_OBS)] for i in range(N_OBS)]
    innovation_covariance = [[la.add(covariance[i][j], R[i][j]) for j in range(N_OBS)] for i in range(N_OBS)]
    cholesky = la.cholesky(innovation_covariance)
    # K = P Hᵀ S⁻¹: row i of K solves S k = (P Hᵀ)ᵢ, since S is symmetric.
    gain = [la.cholesky_solve(cholesky, covariance[i][:N_OBS]) for i in range(len(state))]
    residual = [la.sub(z[i], state[i]) for i in range(N_OBS)]
    new_state = [la.add(x, la.dot(k, residual)) for x, k in zip(state, gain)]
    n = len(state)
    identity_minus_kh = [[la.sub(float(i == j), gain[i][j]) if j < N_OBS else float(i == j) for j in range(n)] for i in range(n)]
    new_covariance = la.madd(la.sandwich(identity_minus_kh, covariance), la.sandwich(gain, R))
    whitened = la.solve_lower(cholesky, residual)
    log_det = 2 * sum(torch.log(cholesky[i][i]) for i in range(N_OBS))
    log_likelihood = -0.5 * (sum(w * w for w in whitened) + log_det + N_OBS * LOG_2PI)
    zero = torch.zeros_like(log_likelihood)
    return {
        "state": la.where(valid, new_state, state),
        "covariance": la.where(valid, new_covariance, covariance),
        "residual": [torch.where(valid, r, zero) for r in residual],
        "innovation_covariance": innovation_covariance,
        "log_likelihood": torch.where(valid, log_likelihood, zero),
    }


def predict(state: Tensor, covariance: Tensor, transition: Tensor, process_noise: Tensor) -> tuple[Tensor, Tensor]:
    """Dense :func:`predict_entries`: ``[*B, 6]``, ``[*B, 6, 6]`` in and out."""
    x, P = predict_entries(la.unpack_vector(state), la.unpack(covariance), la.unpack(transition), la.unpack(process_noise))
    return la.pack(x, like=state[..., 0]), la.pack(P, like=state[..., 0])


def update(state: Tensor, covariance: Tensor, z: Tensor, R: Tensor, valid: Tensor) -> dict[str, Tensor]:
    """Dense :func:`update_entries`: ``state [*B, 6]``, ``covariance [*B, 6, 6]``, ``z [*B, 4]``,
    ``R [*B, 4, 4]``, ``valid [*B]``; returns tensors of the same layout."""
    out = update_entries(la.unpack_vector(state), la.unpack(covariance), la.unpack_vector(z), la.unpack(R), valid)
    like = state[..., 0]
    return {
        "state": la.pack(out["state"], like),
        "covariance": la.pack(out["covariance"], like),
        "residual": la.pack(out["residual"], like),
        "innovation_covariance": la.pack(out["innovation_covariance"], like),
        "log_likelihood": out["log_likelihood"],
    }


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
        """Whether the kernels and the dense path compute this filter's update: the default
        measurement model, linear update."""
        return self.sigma_points is None and backends.implementation(self.measurement) is PositionVelocity

    def initial_entries(self, z, R, mask, state) -> tuple[la.Vector, la.Matrix, Tensor]:
        """A track's start (entries) and the point it consumed; see :func:`initial_estimate`."""
        init_state, init_cov, used = initial_estimate(z, R, mask, self.initial_acceleration_std**2)
        return la.unpack_vector(init_state), la.unpack(init_cov), used

    def predict_entries(self, state: dict, dt: Tensor) -> tuple[la.Vector, la.Matrix]:
        """The prior from the previous posterior with the motion model's ``F(dt)``, ``Q(dt)``."""
        return predict_entries(
            la.unpack_vector(state[keys.POSTERIOR_STATE]), la.unpack(state[keys.POSTERIOR_COVARIANCE]),
            self.motion.transition_entries(dt), self.motion.process_noise_entries(dt))

    def _serves(self, tensors) -> bool:
        return backends.native_serves(self, tensors, [self.motion, self.measurement], [self.motion.log_noise_std])

    def native_step(self, inputs, state):
        if not self._serves([*inputs, *state.values()]):
            return None
        return native.run_step([self.motion], *inputs, self.initial_acceleration_std**2, self.float64_fallback, state)

    def native_sequence(self, inputs, carry, wanted=None):
        if not self._serves([*inputs, *carry.values()]):
            return None
        return native.run_sequence([self.motion], *inputs, self.initial_acceleration_std**2, self.float64_fallback, carry,
                                   wanted=wanted)

    def differentiable_sequence(self, z, R, mask, dt, is_init, carry, wanted=None, extras=None):
        if backends.implementation(self) is not KalmanFilter or self.compile or not self.fast_paths_apply():
            return None
        if self.native and backends.kernel_accepts([z, R, dt, *carry.values()]):  # the IMM's recursion operator, one mode
            return dense.run_kf(self.motion, z, R, mask, dt, is_init, self.initial_acceleration_std**2, carry, wanted)
        return scan.run_kf(self.motion, z, R, mask, dt, is_init, self.initial_acceleration_std**2, carry, wanted)

    def step(self, z, R, mask, dt, is_init, state):
        if not self.fast_paths_apply():
            return self.model_step(z, R, mask, dt, is_init, state)
        x, P, used = self.initial_entries(z, R, mask, state)
        if keys.POSTERIOR_STATE in state:
            safe_dt = torch.where(is_init, 1.0, dt)  # a new track's dt is meaningless
            pred_x, pred_P = self.predict_entries(state, safe_dt)
            x, P = la.where(is_init, x, pred_x), la.where(is_init, P, pred_P)
        prior_state, prior_cov = la.pack(x, like=dt), la.pack(P, like=dt)
        updates = mask & ~(used & is_init[..., None])
        residuals, covariances, log_likelihoods = [], [], []
        for point in range(z.shape[-2]):
            out = update_entries(x, P, la.unpack_vector(z[..., point, :]), la.unpack(R[..., point, :, :]), updates[..., point])
            x, P = out["state"], out["covariance"]
            residuals.append(la.pack(out["residual"], like=dt))
            covariances.append(la.pack(out["innovation_covariance"], like=dt))
            log_likelihoods.append(out["log_likelihood"])
        return schema_outputs(prior_state, prior_cov, la.pack(x, like=dt), la.pack(P, like=dt),
                              residuals, covariances, log_likelihoods, updates)

    def model_step(self, z, R, mask, dt, is_init, state):
        """The step for any measurement model on dense tensors (:mod:`estimators.updates`):
        the EKF, or the UKF with :attr:`sigma_points`."""
        context = {k: state[k] for k in self.measurement.context_keys}
        x, P, used = initial_estimate(z, R, mask, self.initial_acceleration_std**2, self.measurement, context)
        if keys.POSTERIOR_STATE in state:
            safe_dt = torch.where(is_init, 1.0, dt)
            pred_x, pred_P = self.predict_entries(state, safe_dt)
            starts = is_init[..., None]
            x = torch.where(starts, x, la.pack(pred_x, like=dt))
            P = torch.where(starts[..., None], P, la.pack(pred_P, like=dt))
        prior_state, prior_cov = x, P
        updates = mask & ~(used & is_init[..., None])
        residuals, covariances, log_likelihoods = [], [], []
        for point in range(z.shape[-2]):
            out = measurement_update(x, P, z[..., point, :], R[..., point, :, :], updates[..., point], self.measurement,
                                     {k: v[..., point, :] for k, v in context.items()}, self.sigma_points)
            x, P = out["state"], out["covariance"]
            residuals.append(out["residual"])
            covariances.append(out["innovation_covariance"])
            log_likelihoods.append(out["log_likelihood"])
        return schema_outputs(prior_state, prior_cov, x, P, residuals, covariances, log_likelihoods, updates)


class UnscentedKalmanFilter(KalmanFilter):
    """Unscented Kalman filter: the update propagates sigma points of the prior through ``h``.

    The motion models are linear, so the prediction is the Kalman filter's (the unscented
    transform of a linear map is exact); each sequential update draws
    :class:`~estimators.updates.SigmaPoints` from its own prior. Same schema and arguments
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


# The kernel (estimators/kernels/filters.cpp) and the dense path compute these equations.
backends.register(KalmanFilter, ("step", "initial_entries", "predict_entries"))
