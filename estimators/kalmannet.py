"""KalmanNet, architecture #2 (Revach et al. 2022), as a schema estimator.

The prior comes from an injected motion model, ``x⁻ = F(dt) x⁺``; each real point of a
step is one sequential update ``x⁺ = x⁻ + K(z − Hx⁻)`` whose gain ``K`` the
:class:`GainNetwork` computes from four L2-normalised features (docs/design.md, "KalmanNet
facts"):

* F1 ``z − z_last``: this point minus the measurement of the last update;
* F2 ``z − Hx⁻``: the innovation;
* F3 ``x⁺_last − x⁺_previous``: the change of the posterior over the last update;
* F4 ``x⁺_last − x⁻_last``: the correction the last update made.

A point's "prior" is the state before its update: ``F(dt)`` applied to the last posterior
for the step's first update, the previous point's posterior for the others (F = I within
a step). Every quantity the features and GRUs carry is the one of the last *update*, so a
masked point or a missed step (no real point) changes none of them; a missed step only
predicts the state. ``is_init`` restarts a track as the Kalman filter does: ``x₀ = (z, 0,
0)`` from its first real point, the step's other points are updates, and the hidden states
return to ``vec(Q₀)``, ``vec(Σ₀)``, ``vec(S₀)``; the last-update memory becomes ``x₀`` (and
``z₀``), as the reference's ``InitSequence`` does.

Covariances are the ones the gain implies (:mod:`estimators.implied_covariance`), with the
acceleration block NaN and marked unknown.

Input scaling: features are unit vectors, so their overall size never reaches the
network, but the *ratios* between components do (a 1 m position error and a 1 m/s
velocity error weigh the same in F2). ``state_scale`` sets the unit of each state
component for the network: features are divided by it before normalising, and the gain is
learned in those units, ``K = D K̃ D_H⁻¹`` with ``D = diag(state_scale)``. The default
(ones, SI units) is the reference's behaviour.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as nnf
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Unbounded

from estimators import backends, keys
from estimators.ops import kalmannet as ops_kalmannet
from estimators.base import Estimator
from estimators.equations import initial_estimate, select
from estimators.gain_network import GainNetwork  # noqa: F401  (importable from here)
from estimators.implied_covariance import (
    UNKNOWN, assemble_covariance, implied_covariance, known_entries, log_likelihood_from_cholesky,
)
from estimators.motion import ConstantAcceleration, MotionModel

# The outputs that need the covariances the gains imply (run_sequence's ``covariances``).
COVARIANCE_OUTPUT_KEYS = (
    keys.PRIOR_COVARIANCE, keys.POSTERIOR_COVARIANCE, keys.POSTERIOR_COVARIANCE_KNOWN, keys.INNOVATION_COVARIANCE,
    keys.INNOVATION_LOG_LIKELIHOOD, keys.KALMANNET_COVARIANCE_VALID, keys.KALMANNET_INNOVATION_VALID,
)

M, N = keys.STATE_DIM, keys.MEASUREMENT_DIM
FEATURE_EPS = 1e-12  # the reference's eps of F.normalize

# The part of the state the features need, keyed as in the schema; see keys.py.
MEMORY_KEYS = (
    keys.KALMANNET_LAST_POSTERIOR,
    keys.KALMANNET_PREVIOUS_POSTERIOR,
    keys.KALMANNET_LAST_PRIOR,
    keys.KALMANNET_LAST_MEASUREMENT,
)
HIDDEN_KEYS = (keys.KALMANNET_HIDDEN_Q, keys.KALMANNET_HIDDEN_SIGMA, keys.KALMANNET_HIDDEN_S)


def _normalise(x: Tensor) -> Tensor:
    return nnf.normalize(x, p=2.0, dim=-1, eps=FEATURE_EPS)


def _matrix_tensor(value, size: int, default: float, name: str) -> Tensor:
    """Q₀, Σ₀ or S₀ from None (``default · I``), a scalar, or a ``size x size`` matrix."""
    if value is None:
        return default * torch.eye(size)
    value = torch.as_tensor(value, dtype=torch.float32)
    if value.ndim == 0:
        return value * torch.eye(size)
    if tuple(value.shape) != (size, size) or not torch.isfinite(value).all():
        raise ValueError(f"{name}: expected a finite scalar or {size}x{size} matrix, got shape {tuple(value.shape)}")
    return value


class KalmanNet(Estimator):
    """KalmanNet (architecture #2) over the 6-D state with an injected motion model.

    Per step: on ``is_init`` start from the first real point and reset the hidden states,
    otherwise predict ``x⁻ = F(dt) x⁺``; then one learned-gain update per remaining real
    point. Writes the schema's prior, posterior and innovation keys with the covariances
    the gains imply (acceleration block NaN, marked unknown in ``("posterior",
    "covariance_known")``; prior covariance likewise NaN where unknown), and its own state
    under ``("kalmannet", ...)``. ``forward`` is one step; :meth:`run_sequence` is the fast
    path over a whole ``[*B, T]`` sequence (the same numbers as
    :func:`~estimators.rollout.rollout`), and what training should call.

    Args:
        motion: the motion model giving ``F(dt)`` (default
            :class:`~estimators.motion.ConstantAcceleration`; its ``Q`` is not used).
        initial_q: Q₀ for ``h_Q = vec(Q₀)``: None (I), a scalar times I, or a 6x6 matrix.
        initial_sigma: Σ₀ for ``h_Σ`` (default 0).
        initial_s: S₀ for ``h_S``, 4x4 (default I).
        state_scale: per-component units of the network (6 positive numbers, default
            ones); see the module docstring, "Input scaling".
        in_mult, out_mult: width multipliers (the reference's 5 and 40).
        zero_initial_gain: start FC2's output layer at zero, so the untrained filter is the
            motion model's prediction (K = 0) and training grows the gain from there. With the
            reference's random initialisation the untrained closed loop is unstable on radar
            clusters: every training loss of the study's default data was non-finite (126 of
            126 steps skipped, measured), so nothing was ever learned.
        validate: check each step's inputs.
        native: on the CPU, run the recurrence on the fused kernels of :mod:`estimators.ops`
            (the same numbers up to rounding, several times faster): inference wherever no
            gradient is needed, and training of the network's weights through
            ``run_sequence(covariances=False)``; other devices, and gradients for anything else
            (the inputs, the covariance outputs), take the torch path.

    Example:
        >>> import torch
        >>> from estimators import KalmanNet, rollout
        >>> from estimators.testing import random_sequence
        >>> knet = KalmanNet()
        >>> out = rollout(knet, random_sequence(batch=3, steps=10))
        >>> out["posterior", "state"].shape, bool(out["posterior", "covariance_known"][0, 0, 4, 4])
        (torch.Size([3, 10, 6]), False)
    """

    state_keys = (keys.POSTERIOR_STATE, *HIDDEN_KEYS, *MEMORY_KEYS)
    extra_out_keys = (keys.KALMANNET_GAIN, keys.KALMANNET_COVARIANCE_VALID, keys.KALMANNET_INNOVATION_VALID)

    def __init__(
        self,
        motion: MotionModel | None = None,
        initial_q=None,
        initial_sigma=None,
        initial_s=None,
        state_scale: Sequence[float] | Tensor | None = None,
        in_mult: int = 5,
        out_mult: int = 40,
        zero_initial_gain: bool = True,
        validate: bool = True,
        native: bool = True,
    ) -> None:
        # No float64 fallback: it recomputes tracks whose 6x6 posterior is not factorable,
        # and KalmanNet's never is (its acceleration block is unknown, NaN); the implied
        # covariance's own validity is reported in ("kalmannet", "covariance_valid").
        super().__init__(validate=validate, float64_fallback=False, native=native)
        self.motion = motion if motion is not None else ConstantAcceleration()
        self.gain_network = GainNetwork(M, N, in_mult, out_mult)
        if zero_initial_gain:
            nn.init.zeros_(self.gain_network.fc2[2].weight)
            nn.init.zeros_(self.gain_network.fc2[2].bias)
        self.register_buffer("initial_hidden_q", _matrix_tensor(initial_q, M, 1.0, "initial_q").flatten())
        self.register_buffer("initial_hidden_sigma", _matrix_tensor(initial_sigma, M, 0.0, "initial_sigma").flatten())
        self.register_buffer("initial_hidden_s", _matrix_tensor(initial_s, N, 1.0, "initial_s").flatten())
        if state_scale is not None:
            state_scale = torch.as_tensor(state_scale, dtype=torch.float32)
            if tuple(state_scale.shape) != (M,) or not (torch.isfinite(state_scale) & (state_scale > 0)).all():
                raise ValueError(f"state_scale: expected {M} positive finite numbers, got {state_scale.tolist()}")
        self.register_buffer("state_scale", state_scale)

    def state_spec(self, batch_shape, dtype, device):
        b = tuple(batch_shape)

        def real(*shape):
            return Unbounded(shape=(*b, *shape), dtype=dtype, device=device)

        def flag(*shape):
            return keys.binary_spec((*b, *shape), device)

        return {
            keys.KALMANNET_HIDDEN_Q: real(M * M),
            keys.KALMANNET_HIDDEN_SIGMA: real(M * M),
            keys.KALMANNET_HIDDEN_S: real(N * N),
            keys.KALMANNET_LAST_POSTERIOR: real(M),
            keys.KALMANNET_PREVIOUS_POSTERIOR: real(M),
            keys.KALMANNET_LAST_PRIOR: real(M),
            keys.KALMANNET_LAST_MEASUREMENT: real(N),
            keys.KALMANNET_COVARIANCE_VALID: flag(),
        }

    def output_spec(self, batch_shape, n_points, dtype=torch.float32, device=None):
        # The gain and the innovation flags have the step's P axis, which state_spec lacks.
        spec = super().output_spec(batch_shape, n_points, dtype, device)
        b = tuple(batch_shape)
        spec[keys.KALMANNET_GAIN] = Unbounded(shape=(*b, n_points, M, N), dtype=dtype, device=device)
        spec[keys.KALMANNET_INNOVATION_VALID] = keys.binary_spec((*b, n_points), device)
        return spec

    def _check_dtype(self, z: Tensor) -> None:
        weight = self.gain_network.fc2[0].weight
        if z.dtype != weight.dtype:
            raise ValueError(
                f"key {keys.MEASUREMENT_Z!r}: dtype {z.dtype}, but KalmanNet's parameters are {weight.dtype}; "
                f"convert the module (e.g. .to({z.dtype}))"
            )
        if z.device != weight.device:
            raise ValueError(f"key {keys.MEASUREMENT_Z!r}: on {z.device}, but KalmanNet's parameters are on {weight.device}")

    def step(self, z, R, mask, dt, is_init, state):
        return self._step(z, R, mask, dt, is_init, state, use_kernel=False)

    # What runs it (estimators.backends decides): the step kernel, the inference kernel over a
    # whole sequence, and the training kernel (gradients of the weights).
    step_kernel = sequence_kernel = training_kernel = True

    def kernel_components(self):
        """The gain network, whose equations the kernels compute."""
        return [self.gain_network], []

    def native_step(self, inputs, state):
        return self._step(*inputs, state, use_kernel=True)

    def _kernel_recurrence(self, z, updates, transition, is_init, init_state, state, R=None, init_cov=None, train=False) -> dict:
        """The recurrence over ``[N, T, ...]`` sequences on the kernel: ``_recurrence``'s
        outputs stacked over time (differentiable in the weights with ``train``), and with
        ``R`` and ``init_cov`` those of :meth:`_covariance_outputs` instead of ``"gains"`` and
        ``"residuals"``."""
        initial = (self.initial_hidden_q, self.initial_hidden_sigma, self.initial_hidden_s)
        inputs = (self.gain_network, initial, self.state_scale, z, updates, transition, is_init, init_state, state)
        out = ops_kalmannet.train_kalmannet(*inputs) if train else ops_kalmannet.run_kalmannet(*inputs, R, init_cov)
        out[keys.INNOVATION_MASK] = updates
        if R is not None:
            out[keys.KALMANNET_GAIN], out[keys.INNOVATION_RESIDUAL] = out.pop("gains"), out.pop("residuals")
            out[keys.POSTERIOR_COVARIANCE_KNOWN] = known_entries(updates.any(-1) | is_init)
        return out

    def _step(self, z, R, mask, dt, is_init, state, use_kernel):
        self._check_dtype(z)
        batch, n_points = z.shape[:-2], z.shape[-2]
        z, R = z.reshape(-1, n_points, N), R.reshape(-1, n_points, N, N)
        mask, dt, is_init = mask.reshape(-1, n_points), dt.reshape(-1), is_init.reshape(-1)
        state = {k: v.reshape(-1, *v.shape[len(batch):]) for k, v in state.items()}
        init_state, init_cov, used = initial_estimate(z, R, mask, 1.0)
        updates = mask & ~(used & is_init[:, None])
        safe_dt = torch.where(is_init, torch.ones_like(dt), dt)  # dt of a new track is meaningless
        inputs = (z, updates, self.motion.transition(safe_dt), is_init, init_state)
        if use_kernel:
            out = self._kernel_recurrence(*(t.unsqueeze(1) for t in inputs), state, R.unsqueeze(1), init_cov.unsqueeze(1))
            out = {k: v.squeeze(1) for k, v in out.items()}
        else:
            out = self._recurrence(*inputs, state)
            out.update(self._covariance_outputs(out.pop("gains"), out.pop("residuals"), R, updates, is_init, init_cov))
        return {k: v.reshape(torch.Size([*batch, *v.shape[1:]])) for k, v in out.items()}

    def run_sequence(self, sequence: TensorDictBase, state: TensorDictBase | None = None, covariances: bool = True,
                     out_keys=None) -> TensorDictBase:
        """The fast path of :func:`~estimators.rollout.rollout`: same result, less per-step work.

        Everything that does not depend on the recurrence (initial estimates, ``F(dt)``,
        which points update, and all implied covariances) is computed for the whole
        sequence at once; the Python loop over time runs the network and the state update
        only, skipping restarts and masking on steps where no track needs them. Where no
        gradient is needed on the CPU, the fused kernel runs the whole recurrence and the
        covariances instead (``native``).

        Args:
            sequence: ``[*B, T]`` step inputs of the schema.
            state: optional ``[*B]`` state_keys to continue from (truncated
                backpropagation through time: pass the previous window's last step,
                detached); without it the first step must start every track.
            covariances: compute the implied covariances, NIS inputs and flags (the
                schema's full output). Training on a state loss does not need them: False
                leaves out the covariance, log-likelihood and validity keys (about a third
                of the inference time at batch 256) and keeps states, residuals and gains.
            out_keys: the outputs wanted (None: all); the covariances are computed only if
                one of them is wanted (``covariances`` and ``out_keys`` must both ask), so
                a state loss trains on the training kernel.

        Returns:
            ``[*B, T]`` tensordict with ``out_keys``, equal to ``rollout(self, sequence)``.
        """
        if sequence.batch_dims < 1 or sequence.batch_size[-1] == 0:
            raise ValueError(f"sequence needs batch dims [*B, T] with T > 0, got batch_size {tuple(sequence.batch_size)}")
        self._check_sequence(sequence, state)
        z = sequence.get(keys.MEASUREMENT_Z)
        self._check_dtype(z)
        if out_keys is not None:
            covariances = covariances and any(k in COVARIANCE_OUTPUT_KEYS for k in out_keys)
        batch, steps, n_points = sequence.batch_size[:-1], z.shape[-3], z.shape[-2]
        z = z.reshape(-1, steps, n_points, N)
        R = sequence.get(keys.MEASUREMENT_R).reshape(-1, steps, n_points, N, N)
        mask = sequence.get(keys.MEASUREMENT_MASK).reshape(-1, steps, n_points)
        dt = sequence.get(keys.DT).reshape(-1, steps)
        is_init = sequence.get(keys.IS_INIT).reshape(-1, steps)
        carry = {} if state is None else {k: state.get(k).reshape(-1, *state.get(k).shape[len(batch):]) for k in self.state_keys}

        init_state, init_cov, used = initial_estimate(z, R, mask, 1.0)
        updates = mask & ~(used & is_init[..., None])
        transition = self.motion.transition(torch.where(is_init, torch.ones_like(dt), dt))
        path = backends.sequence_path(self, [z, R, dt, transition, *carry.values()], covariances)
        if path == backends.SEQUENCE_KERNEL:
            stacked = self._kernel_recurrence(z, updates, transition, is_init, init_state, carry, *((R, init_cov) if covariances else ()))
        elif path == backends.TRAINING_KERNEL:
            stacked = self._kernel_recurrence(z, updates, transition, is_init, init_state, carry, train=True)
        else:
            stacked = self._loop_recurrence(z, updates, transition, is_init, init_state, carry)
        if "gains" in stacked:  # the covariance outputs, unless the kernel computed them
            gains, residuals = stacked.pop("gains"), stacked.pop("residuals")
            if covariances:
                stacked.update(self._covariance_outputs(gains, residuals, R, updates, is_init, init_cov))
            else:
                stacked.update({keys.KALMANNET_GAIN: gains, keys.INNOVATION_RESIDUAL: residuals})
        shape = (*batch, steps)
        wanted = stacked.keys() if out_keys is None else [k for k in out_keys if k in stacked]
        return TensorDict({k: stacked[k].reshape(*shape, *stacked[k].shape[2:]) for k in wanted}, batch_size=shape,
                          device=sequence.device)

    def _loop_recurrence(self, z, updates, transition, is_init, init_state, carry) -> dict:
        """The recurrence over ``[N, T, ...]`` sequences in torch, a Python loop over time."""
        steps = z.shape[1]
        # One host sync up front, so that the loop can skip work no track needs.
        any_restart = is_init.any(0).tolist()
        all_update = updates.all(0).tolist()
        # Time-major copies, so that every step's slice is contiguous (a strided [N, 6, 6]
        # slice would be copied again inside every bmm).
        z_t, updates_t, transition_t, is_init_t, init_state_t = (
            v.transpose(0, 1).contiguous() for v in (z, updates, transition, is_init, init_state)
        )
        per_step = []
        for t in range(steps):
            out = self._recurrence(
                z_t[t], updates_t[t], transition_t[t], is_init_t[t], init_state_t[t], carry,
                any_restart=any_restart[t], all_update=all_update[t],
            )
            carry = {k: out[k] for k in self.state_keys}
            per_step.append(out)
        return {k: torch.stack([o[k] for o in per_step], 1) for k in per_step[0]}

    def _fresh_state(self, init_state: Tensor) -> dict:
        """Hidden states and last-update memory of a track that starts at ``init_state``."""
        n_tracks, dtype = init_state.shape[0], init_state.dtype
        return {
            keys.KALMANNET_HIDDEN_Q: self.initial_hidden_q.to(dtype).expand(n_tracks, -1),
            keys.KALMANNET_HIDDEN_SIGMA: self.initial_hidden_sigma.to(dtype).expand(n_tracks, -1),
            keys.KALMANNET_HIDDEN_S: self.initial_hidden_s.to(dtype).expand(n_tracks, -1),
            keys.KALMANNET_LAST_POSTERIOR: init_state,
            keys.KALMANNET_PREVIOUS_POSTERIOR: init_state,
            keys.KALMANNET_LAST_PRIOR: init_state,
            keys.KALMANNET_LAST_MEASUREMENT: init_state[:, :N],
        }

    def _recurrence(self, z, updates, transition, is_init, init_state, state, any_restart=True, all_update=None) -> dict:
        """Predict and the step's learned-gain updates on flat ``[N_tracks, ...]`` tensors: the hot path.

        ``any_restart`` False and ``all_update[p]`` True are promises (checked by the caller)
        that let it skip the restart and masking selects; the result is the same.
        """
        if keys.POSTERIOR_STATE in state:
            x = (transition @ state[keys.POSTERIOR_STATE].unsqueeze(-1)).squeeze(-1)
            carry = {k: state[k] for k in (*HIDDEN_KEYS, *MEMORY_KEYS)}
            if any_restart:
                restart = is_init[:, None]
                fresh = self._fresh_state(init_state)
                x = torch.where(restart, init_state, x)
                carry = {k: torch.where(restart, fresh[k], v) for k, v in carry.items()}
        else:
            x, carry = init_state, self._fresh_state(init_state)
        prior_state = x
        h_q, h_sigma, h_s = (carry[k] for k in HIDDEN_KEYS)
        last_post, prev_post, last_prior, last_z = (carry[k] for k in MEMORY_KEYS)

        scale = None if self.state_scale is None else self.state_scale.to(z.dtype)
        gains, residuals = [], []
        for point in range(z.shape[-2]):
            z_point = z[:, point]
            residual = z_point - x[:, :N]
            features = [z_point - last_z, residual, last_post - prev_post, last_post - last_prior]
            if scale is not None:
                features = [f / (scale[:N] if f.shape[-1] == N else scale) for f in features]
            gain, new_h_q, new_h_sigma, new_h_s = self.gain_network(*map(_normalise, features), h_q, h_sigma, h_s)
            if scale is not None:
                gain = gain * scale[:, None] / scale[:N]  # K = D K̃ D_H⁻¹, physical units
            new_x = x + (gain @ residual.unsqueeze(-1)).squeeze(-1)
            if all_update is not None and all_update[point]:
                prev_post, last_post, last_prior, last_z = last_post, new_x, x, z_point
                h_q, h_sigma, h_s, x = new_h_q, new_h_sigma, new_h_s, new_x
            else:
                # Commit only where this point is real: a masked point changes nothing.
                valid = updates[:, point, None]
                prev_post = torch.where(valid, last_post, prev_post)
                last_post = torch.where(valid, new_x, last_post)
                last_prior = torch.where(valid, x, last_prior)
                last_z = torch.where(valid, z_point, last_z)
                h_q = torch.where(valid, new_h_q, h_q)
                h_sigma = torch.where(valid, new_h_sigma, h_sigma)
                h_s = torch.where(valid, new_h_s, h_s)
                x = torch.where(valid, new_x, x)
                gain = torch.where(valid[..., None], gain, torch.zeros_like(gain))
                residual = torch.where(valid, residual, torch.zeros_like(residual))
            gains.append(gain)
            residuals.append(residual)
        return {
            keys.PRIOR_STATE: prior_state,
            keys.POSTERIOR_STATE: x,
            keys.INNOVATION_MASK: updates,
            keys.KALMANNET_HIDDEN_Q: h_q,
            keys.KALMANNET_HIDDEN_SIGMA: h_sigma,
            keys.KALMANNET_HIDDEN_S: h_s,
            keys.KALMANNET_LAST_POSTERIOR: last_post,
            keys.KALMANNET_PREVIOUS_POSTERIOR: prev_post,
            keys.KALMANNET_LAST_PRIOR: last_prior,
            keys.KALMANNET_LAST_MEASUREMENT: last_z,
            "gains": torch.stack(gains, 1),
            "residuals": torch.stack(residuals, 1),
        }

    @staticmethod
    def _covariance_outputs(gains, residuals, R, updates, is_init, init_cov) -> dict:
        """Innovation and prior/posterior covariances the gains imply, for any leading dims ``[*L]``.

        ``gains [*L, P, 6, 4]``, ``residuals [*L, P, 4]``, ``R [*L, P, 4, 4]``, ``updates [*L, P]``,
        ``is_init [*L]``, ``init_cov [*L, 6, 6]``. The prior covariance is the one implied by
        the step's first update (on a restart: the initial ``R₀`` block); the posterior's by
        its last. With no update and no restart (a missed detection) nothing is known:
        NaN, all unknown, not valid.
        """
        n_points = gains.shape[-3]
        implied = implied_covariance(gains, R)
        eye = torch.eye(N, dtype=R.dtype, device=R.device)
        # Where no update happened S is a placeholder I (as the Kalman filter pads); the
        # innovation mask says so.
        innovation_cov = torch.where(updates[..., None, None], implied.innovation_covariance, eye)
        innovation_valid = implied.innovation_valid & updates
        log_likelihood = log_likelihood_from_cholesky(residuals, implied.innovation_cholesky, implied.innovation_valid)
        log_likelihood = torch.where(updates, log_likelihood, 0.0)

        any_update = updates.any(-1)
        if n_points == 1:
            def pick(value, which):
                return value[..., 0, :, :] if value.ndim > updates.ndim else value[..., 0]
            first = last = None
        else:
            index = torch.arange(n_points, device=updates.device)
            first = torch.where(updates, index, n_points).amin(-1).clamp_max(n_points - 1)
            last = torch.where(updates, index, -1).amax(-1).clamp_min(0)

            def pick(value, which):  # value [*L, P, ...] at the update ``which`` [*L]
                return select(value, which)

        # Select on the 4x4 and 2x4 blocks, then assemble once. A restart's state is its
        # first point: its observed block is that point's R, its error independent of the
        # (unknown) acceleration. A missed detection knows nothing (NaN).
        restart, has_update = is_init[..., None, None], any_update[..., None, None]
        start_observed, start_cross = init_cov[..., :N, :N], torch.zeros_like(init_cov[..., N:, :N])

        def block(first_choice, first_value, second_choice, second_value):
            return torch.where(first_choice, first_value, torch.where(second_choice, second_value, UNKNOWN))

        prior_cov = assemble_covariance(
            block(restart, start_observed, has_update, pick(implied.prior_observed, first)),
            block(restart, start_cross, has_update, pick(implied.prior_cross, first)),
        )
        posterior_cov = assemble_covariance(
            block(has_update, pick(implied.posterior_observed, last), restart, start_observed),
            block(has_update, pick(implied.posterior_cross, last), restart, start_cross),
        )
        # A restart's R₀ is positive definite: the inputs were validated (or are trusted).
        covariance_valid = torch.where(any_update, pick(implied.posterior_valid, last), is_init)
        return {
            keys.PRIOR_COVARIANCE: prior_cov,
            keys.POSTERIOR_COVARIANCE: posterior_cov,
            keys.POSTERIOR_COVARIANCE_KNOWN: known_entries(any_update | is_init),
            keys.INNOVATION_RESIDUAL: residuals,
            keys.INNOVATION_COVARIANCE: innovation_cov,
            keys.INNOVATION_LOG_LIKELIHOOD: log_likelihood,
            keys.KALMANNET_GAIN: gains,
            keys.KALMANNET_COVARIANCE_VALID: covariance_valid,
            keys.KALMANNET_INNOVATION_VALID: innovation_valid,
        }


# The kernels (estimators/kernels/kalmannet*.cpp) compute these equations.
backends.register(KalmanNet, ("step", "_step", "_recurrence", "_loop_recurrence", "_covariance_outputs", "_fresh_state"))
