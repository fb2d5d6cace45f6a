"""Interacting multiple model (IMM) estimator (Bar-Shalom, Li, Kirubarajan 2001, §11.6.6).

All models share the 6-D state, so mixing and combination are plain moment matching.
Mode likelihoods are kept in the log domain; a missed detection (no real point) leaves the
mode probabilities at the predicted ones, ``μ = c̄``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torchrl.data import Unbounded

from estimators import backends, dense, keys
from estimators.ops import library
from estimators.ops import filters
from estimators import equations as eq
from estimators.base import Estimator
from estimators.equations import SigmaPoints
from estimators.kalman import KalmanFilter, checked_initial_acceleration_std, schema_outputs
from estimators.measurements import MeasurementModel, PositionVelocity
from estimators.motion import ConstantAcceleration, ConstantTurn, ConstantVelocity, MotionModel

# Default turn rate of the two coordinated-turn models: 0.35 rad/s (20°/s) is a car
# turning at an urban junction (radius ~15-30 m at 5-10 m/s); gentler turns and lane
# changes are covered by mixing CT with CV/CA.
DEFAULT_TURN_RATE = 0.35
# Probability of staying in a mode per step. Radar steps of one target arrive at ~13.5-50 Hz
# (one to four radars see it), so 0.97 is an expected sojourn of ~33 steps, about 1-2 s:
# the length of a turn-in, a lane change or a braking phase.
DEFAULT_STAY_PROBABILITY = 0.97


def default_models() -> list[MotionModel]:
    """CV, CA, CT(+ω), CT(−ω): cruise, speed changes, left and right turns."""
    return [
        ConstantVelocity(noise_std=0.5),
        ConstantAcceleration(noise_std=0.5),
        ConstantTurn(turn_rate=DEFAULT_TURN_RATE, noise_std=0.5),
        ConstantTurn(turn_rate=-DEFAULT_TURN_RATE, noise_std=0.5),
    ]


def uniform_transition(n_models: int, stay_probability: float = DEFAULT_STAY_PROBABILITY) -> list[list[float]]:
    """A Markov matrix that stays with ``stay_probability`` and switches uniformly otherwise."""
    if n_models == 1:
        return [[1.0]]
    switch = (1.0 - stay_probability) / (n_models - 1)
    return [[stay_probability if i == j else switch for j in range(n_models)] for i in range(n_models)]


def _check_probabilities(name: str, value: Tensor, shape: tuple) -> None:
    if tuple(value.shape) != shape:
        raise ValueError(f"{name}: shape {tuple(value.shape)}, expected {shape}")
    if not torch.isfinite(value).all() or (value < 0).any():
        raise ValueError(f"{name}: entries must be finite probabilities >= 0")
    sums = value.sum(-1)
    if not torch.allclose(sums, torch.ones_like(sums), atol=1e-6):
        raise ValueError(f"{name}: rows must sum to 1, got sums {sums.tolist()}")


class IMM(Estimator):
    """Interacting multiple model filter over a bank of motion models.

    Per step: mixing with the Markov transition matrix ``p_ij``, model-matched prediction
    and sequential updates over the step's real points, mode probabilities from the
    log-likelihoods, and combination by moment matching. Writes the combined prior
    (predicted) and posterior, the innovation of the mixture for each update, and its own
    recurrent state under ``("imm", ...)``.

    Args:
        models: the motion models (default :func:`default_models`: CV, CA, CT(±0.35 rad/s)).
        transition: ``r x r`` Markov matrix, rows summing to 1; entry (i, j) is the
            probability of switching from model i to model j in one step (default
            :func:`uniform_transition`, staying with probability 0.97).
        initial_probabilities: mode probabilities at a track's start (default uniform).
        learnable_transition: fit the transition matrix by gradient descent (row-wise
            softmax of logits keeps it a Markov matrix).
        measurement: the measurement model (default
            :class:`~estimators.measurements.PositionVelocity`); a nonlinear one makes every
            mode an EKF, or a UKF with ``sigma_points``.
        sigma_points: :class:`~estimators.equations.SigmaPoints` for unscented modes (default
            None: linearised updates).
        initial_acceleration_std: prior acceleration std at a track's start (m/s²).
        validate: check each step's inputs.
        float64_fallback, compile, native: see :class:`~estimators.base.Estimator`.

    Example:
        >>> from estimators import IMM, rollout
        >>> from estimators.testing import random_sequence
        >>> out = rollout(IMM(), random_sequence(batch=3, steps=20))
        >>> out["imm", "probabilities"].shape
        torch.Size([3, 20, 4])
    """

    state_keys = (keys.IMM_PROBABILITIES, keys.IMM_STATE, keys.IMM_COVARIANCE)
    extra_out_keys = (keys.IMM_PRIOR_PROBABILITIES,)
    factorable_keys = (keys.POSTERIOR_COVARIANCE, keys.IMM_COVARIANCE)  # each model's, too

    def __init__(
        self,
        models: Sequence[MotionModel] | None = None,
        transition: Sequence[Sequence[float]] | Tensor | None = None,
        initial_probabilities: Sequence[float] | Tensor | None = None,
        learnable_transition: bool = False,
        measurement: MeasurementModel | None = None,
        sigma_points: SigmaPoints | None = None,
        initial_acceleration_std: float = 3.0,
        validate: bool = True,
        float64_fallback: bool = True,
        compile: bool = False,
        native: bool = True,
    ) -> None:
        super().__init__(validate=validate, float64_fallback=float64_fallback, compile=compile, native=native)
        self.set_measurement(measurement if measurement is not None else PositionVelocity())
        self.sigma_points = sigma_points
        self.models = nn.ModuleList(models if models is not None else default_models())
        r = len(self.models)
        if r == 0:
            raise ValueError("models: an IMM needs at least one motion model")
        transition = torch.as_tensor(transition if transition is not None else uniform_transition(r), dtype=torch.float64)
        _check_probabilities("transition", transition, (r, r))
        initial = torch.full((r,), 1.0 / r, dtype=torch.float64) if initial_probabilities is None else torch.as_tensor(initial_probabilities, dtype=torch.float64)
        _check_probabilities("initial_probabilities", initial, (r,))
        # log p_ij; zeros become -inf and stay exactly zero under the softmax. Kept in float64
        # (cast where used) so a float64 run sees the configured numbers exactly.
        self.transition_logits = nn.Parameter(transition.log(), requires_grad=learnable_transition)
        self.register_buffer("initial_probabilities", initial)
        self.initial_acceleration_std = checked_initial_acceleration_std(initial_acceleration_std)

    @property
    def transition_matrix(self) -> Tensor:
        return torch.softmax(self.transition_logits, dim=-1)

    def state_spec(self, batch_shape, dtype, device):
        b, r = tuple(batch_shape), len(self.models)
        return {
            keys.IMM_PROBABILITIES: Unbounded(shape=(*b, r), dtype=dtype, device=device),
            keys.IMM_PRIOR_PROBABILITIES: Unbounded(shape=(*b, r), dtype=dtype, device=device),
            keys.IMM_STATE: Unbounded(shape=(*b, r, 6), dtype=dtype, device=device),
            keys.IMM_COVARIANCE: Unbounded(shape=(*b, r, 6, 6), dtype=dtype, device=device),
        }

    def mix_and_predict(self, state: dict, dt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Mixing (interaction), then each mode's prediction with its own motion model:
        ``c̄ [*B, r]`` and the predicted states ``[*B, r, 6]`` and covariances ``[*B, r, 6, 6]``."""
        dtype = dt.dtype
        c_bar, mixed_states, mixed_covs = eq.mix(state[keys.IMM_PROBABILITIES], state[keys.IMM_STATE],
                                                 state[keys.IMM_COVARIANCE], self.transition_matrix.to(dtype))
        transition = torch.stack([m.transition(dt) for m in self.models], -3)
        process_noise = torch.stack([m.process_noise(dt) for m in self.models], -3)
        return (c_bar, *eq.predict(mixed_states, mixed_covs, transition, process_noise))

    # The kernels and the whole-sequence form compute it for the same configurations as the KF's.
    fast_paths_apply = KalmanFilter.fast_paths_apply

    # What runs it (estimators.backends decides): the step and sequence kernels, the
    # whole-sequence form of estimators.dense.
    step_kernel = sequence_kernel = True

    def kernel_components(self):
        """The models the kernels also compute, and the tensors the step reads beyond its
        parameters; None where they do not compute this filter (another measurement model,
        unscented modes, more models than they hold)."""
        if not self.fast_paths_apply() or len(self.models) > library.MAX_MODELS:
            return None
        return [*self.models, self.measurement], [self.transition_logits, *(t for m in self.models for t in m.tensors())]

    def native_step(self, inputs, state):
        return filters.run_step(list(self.models), *inputs, self.initial_acceleration_std**2, self.float64_fallback, state,
                                transition=self.transition_matrix, initial_probabilities=self.initial_probabilities)

    def native_sequence(self, inputs, carry, wanted=None):
        return filters.run_sequence(list(self.models), *inputs, self.initial_acceleration_std**2, self.float64_fallback, carry,
                                    transition=self.transition_matrix, initial_probabilities=self.initial_probabilities,
                                    wanted=wanted)

    def differentiable_sequence(self, z, R, mask, dt, is_init, carry, wanted=None, extras=None, operator=False):
        return dense.run_imm(list(self.models), self.transition_matrix, self.initial_probabilities, z, R, mask, dt,
                             is_init, self.initial_acceleration_std**2, carry, wanted, operator)

    def step(self, z, R, mask, dt, is_init, state):
        """One step for any measurement model on ``[*B, r, ...]`` tensors: every mode an EKF
        update (:func:`~estimators.equations.kalman_update`), or a UKF one with
        :attr:`sigma_points`; the mixture's predicted measurement and innovation covariance
        moment matched, angles wrapped."""
        r, dtype, batch = len(self.models), z.dtype, z.shape[:-2]
        measurement = self.measurement
        context = {k: state[k] for k in measurement.context_keys}
        init_state, init_cov, used = eq.initial_estimate(z, R, mask, self.initial_acceleration_std**2, measurement, context)
        c_bar = self.initial_probabilities.to(dtype).expand(*batch, r)
        states, covs = init_state.unsqueeze(-2).expand(*batch, r, 6), init_cov.unsqueeze(-3).expand(*batch, r, 6, 6)
        if keys.IMM_PROBABILITIES in state:
            pred_c_bar, pred_states, pred_covs = self.mix_and_predict(state, torch.where(is_init, 1.0, dt))
            starts = is_init[..., None]
            c_bar = torch.where(starts, c_bar, pred_c_bar)
            states = torch.where(starts[..., None], states, pred_states)
            covs = torch.where(starts[..., None, None], covs, pred_covs)
        return self.update(c_bar, states, covs, z, R, mask & ~(used & is_init[..., None]), context)

    def update(self, c_bar: Tensor, states: Tensor, covs: Tensor, z: Tensor, R: Tensor, updates: Tensor,
               context: dict) -> dict:
        """The step's second half on its own: from the predicted mode probabilities ``c̄ [*B, r]``
        and modes ``states [*B, r, 6]``, ``covs [*B, r, 6, 6]``, each point where ``updates
        [*B, P]`` in turn (``z [*B, P, n]``, ``R``, ``context`` entries ``[*B, P, k]``); the
        schema's outputs and the IMM's state. A tracker calls it after gating on the prior,
        without mixing and predicting again."""
        r, dtype, batch = len(self.models), z.dtype, z.shape[:-2]
        measurement = self.measurement
        prior_state, prior_cov = eq.combine(c_bar, states, covs)
        log_weights = c_bar.clamp_min(torch.finfo(dtype).tiny).log()
        over_modes = lambda t: t.unsqueeze(-2).expand(*t.shape[:-1], r, t.shape[-1])  # noqa: E731
        residuals, innovation_covs, log_likelihoods = [], [], []
        for point in range(z.shape[-2]):
            valid = updates[..., point]
            out = eq.measurement_update(states, covs, over_modes(z[..., point, :]),
                                        R[..., point, None, :, :].expand(*batch, r, *R.shape[-2:]),
                                        valid[..., None].expand(*batch, r), measurement,
                                        {k: over_modes(v[..., point, :]) for k, v in context.items()}, self.sigma_points)
            mixture, innovation_cov = eq.combine_measurements(measurement, log_weights.exp(), out["predicted"],
                                                              out["innovation_covariance"])
            innovation_covs.append(innovation_cov)
            residuals.append(torch.where(valid[..., None], measurement.residual(z[..., point, :], mixture), 0.0))
            log_weights, log_likelihood = eq.mode_probabilities(log_weights, out["log_likelihood"], valid)
            log_likelihoods.append(log_likelihood)
            states, covs = out["state"], out["covariance"]
        probabilities = log_weights.exp()
        posterior_state, posterior_cov = eq.combine(probabilities, states, covs)
        return {
            **schema_outputs(prior_state, prior_cov, posterior_state, posterior_cov, residuals, innovation_covs,
                             log_likelihoods, updates),
            keys.IMM_PRIOR_PROBABILITIES: c_bar,
            keys.IMM_PROBABILITIES: probabilities,
            keys.IMM_STATE: states,
            keys.IMM_COVARIANCE: covs,
        }


# The kernel (estimators/kernels/filters.cpp) and the whole-sequence form (estimators/dense.py) compute these equations.
backends.register(IMM, ("step", "update", "mix_and_predict"))
IMM.whole_sequence_class = IMM
