"""What every estimator shares: the schema's keys in and out, validation, one step per call.

An estimator is a :class:`tensordict.nn.TensorDictModuleBase` whose ``forward`` runs one
step for a batch of tracks. Subclasses implement :meth:`Estimator.step` on plain tensors
(the hot path) and name their recurrent ``state_keys``; the base class reads the
tensordict, validates, and writes the outputs back. The module holds parameters only:
the filter state travels in the tensordict, so one instance serves any number of tracks.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.data import Composite

from estimators import backends, equations, keys
from estimators.config import Configurable
from estimators.validation import check_carried_state, check_step_inputs


class Estimator(TensorDictModuleBase, Configurable):
    """Base class of the schema's estimators (see docs/design.md, "The schema").

    Args:
        validate: check every step's inputs (cheap; switch off for a trusted hot path).
        float64_fallback: in lower precision, recompute in float64 the tracks whose
            posterior covariance is not Cholesky-factorable, and cast back. A float32
            covariance cannot represent a condition number beyond ~1e7, which a diffuse
            prior (P0 = 1e4·I) meeting precise measurements (R ~ 1e-6) reaches for a step;
            the recomputed posterior is well conditioned again. Costs one 6x6 Cholesky per
            step when nothing fails.
        compile: run :meth:`step` through ``torch.compile`` (fuses the small-matrix
            algebra; the first call of each shape compiles, which takes seconds). Falls back
            to eager, with a warning, where compilation fails. Applies where the native kernel
            does not (CUDA, training).
        native: use the fused CPU kernel of :mod:`estimators.ops` where it applies (CPU,
            no gradient needed, a supported estimator); otherwise, and with ``native=False``,
            the torch step runs. Both give the same numbers up to rounding.

    Subclasses set ``state_keys`` (the outputs the next step reads back),
    ``extra_out_keys`` (their own outputs beyond the shared ones) and, rarely,
    ``extra_in_keys`` (step inputs beyond the measurement: the oracle reads the truth),
    and implement
    :meth:`step` and :meth:`state_spec`.
    """

    state_keys: tuple = ()
    extra_out_keys: tuple = ()
    extra_in_keys: tuple = ()
    # The covariances ([*B, ..., n, n]) that must be factorable, else float64_fallback redoes the step.
    factorable_keys: tuple = (keys.POSTERIOR_COVARIANCE,)

    def __init__(self, validate: bool = True, float64_fallback: bool = True, compile: bool = False,
                 native: bool = True) -> None:
        super().__init__()
        self.validate = validate
        self.float64_fallback = float64_fallback
        self.compile = compile
        self.native = native
        self._compiled_step = None
        self._set_keys()

    def _set_keys(self) -> None:
        self.in_keys = [*keys.STEP_INPUT_KEYS, *self.extra_in_keys, *self.state_keys]
        out = [*keys.COMMON_OUTPUT_KEYS]
        out += [k for k in (*self.extra_out_keys, *self.state_keys) if k not in out]
        self.out_keys = out

    def set_measurement(self, measurement) -> None:
        """Use ``measurement`` (a :class:`~estimators.measurements.MeasurementModel`): its
        context keys become step inputs, and validation expects its dimension."""
        self.measurement = measurement
        self.extra_in_keys = (*type(self).extra_in_keys, *measurement.context_keys)
        self._set_keys()

    def step(
        self,
        z: Tensor,
        R: Tensor,
        mask: Tensor,
        dt: Tensor,
        is_init: Tensor,
        state: dict,
    ) -> dict:
        """One step on plain tensors.

        Args:
            z: ``[*B, P, n]`` measurement points (``n = 4`` for the default model).
            R: ``[*B, P, n, n]`` their covariances.
            mask: ``[*B, P]`` which points are real.
            dt: ``[*B]`` seconds since the previous step (ignored where ``is_init``).
            is_init: ``[*B]`` bool, this step starts the track.
            state: the previous step's ``state_keys`` (absent entries where every track
                starts here), and this step's ``extra_in_keys``.

        Returns:
            A dict from nested key to tensor: every key of ``out_keys``.
        """
        raise NotImplementedError

    def differentiable_sequence(self, z, R, mask, dt, is_init, carry: dict, wanted=None,
                                extras: dict | None = None, operator: bool = False) -> dict | None:
        """Whole-sequence outputs ``[N, T, ...]`` of the whole-sequence form (flat ``[N, T]``
        inputs, ``carry`` the previous step's ``state_keys`` or empty, ``extras`` the sequence's
        ``extra_in_keys`` flat ``[N, T, ...]``; at least the outputs in ``wanted``, None: all;
        ``operator``: its recursion on the C++ operator), for classes that declare
        ``whole_sequence_class`` (:func:`~estimators.backends.sequence_path` decides when it
        runs). :meth:`run_sequence` falls back to the steps where it returns None or raises
        :class:`~estimators.equations.Unfactorable`."""
        return None

    def _differentiable_sequence(self, sequence: TensorDictBase, state: TensorDictBase | None,
                                 wanted=None, operator: bool = False) -> dict | None:
        inputs, carry, extras = self._flat_sequence(sequence, state)
        try:
            outputs = self.differentiable_sequence(*inputs, carry, wanted, extras, operator)
        except equations.Unfactorable:  # the reference step repairs such tracks in float64
            return None
        if outputs is None:
            return None
        batch, steps = sequence.batch_size[:-1], sequence.batch_size[-1]
        return {k: v.reshape(*batch, steps, *v.shape[2:]) for k, v in outputs.items()}

    def _whole_sequence_checked(self, sequence: TensorDictBase, state: TensorDictBase | None, wanted: list,
                                operator: bool = False) -> dict | None:
        """The whole-sequence form for inference, None where a float32 posterior is not
        positive definite and ``float64_fallback`` is on: the step path then repairs those
        tracks in float64, as it would have step by step."""
        repairs = self.float64_fallback and sequence.get(keys.MEASUREMENT_Z).dtype != torch.float64
        out = self._differentiable_sequence(sequence, state, [*wanted, *self.factorable_keys] if repairs else wanted,
                                            operator)
        if out is None or not repairs:
            return out
        if not all(bool(equations.is_positive_definite(out[k]).all()) for k in self.factorable_keys):
            return None
        return {k: out[k] for k in wanted}

    def _check_sequence(self, sequence: TensorDictBase, state: TensorDictBase | None) -> None:
        """A whole sequence's inputs checked once (unless ``validate`` is off); without ``state``
        its first step must start every track."""
        if self.validate:
            check_step_inputs(sequence, measurement=getattr(self, "measurement", None))
            continues = ~sequence.get(keys.IS_INIT)[..., 0, 0]
            if state is None and continues.any():
                raise ValueError(f"key {keys.IS_INIT!r}: the first step must start every track (or pass state)")
            if state is not None:
                check_carried_state(state, self.state_keys, continues)

    def _flat_sequence(self, sequence: TensorDictBase, state: TensorDictBase | None):
        """A (validated) ``[*B, T]`` sequence's step inputs flat ``[N, T, ...]``, the carried
        state flat ``[N, ...]`` and the sequence's ``extra_in_keys`` flat ``[N, T, ...]``."""
        batch, steps = sequence.batch_size[:-1], sequence.batch_size[-1]
        flat = lambda t: t.reshape(-1, steps, *t.shape[len(batch) + 1:])  # noqa: E731
        inputs = [flat(sequence.get(k)) for k in keys.STEP_INPUT_KEYS]
        inputs[-1] = inputs[-1][..., 0]  # is_init [N, T]
        carry = {} if state is None else {k: state.get(k).reshape(-1, *state.get(k).shape[len(batch):]) for k in self.state_keys}
        return inputs, carry, {k: flat(sequence.get(k)) for k in self.extra_in_keys}

    def _native_sequence(self, sequence: TensorDictBase, state: TensorDictBase | None, wanted: list) -> dict | None:
        """The no-gradient sequence on the sequence kernel (where
        :func:`~estimators.backends.sequence_path` chose it), in plain tensors; None where
        :meth:`native_sequence` gives nothing."""
        inputs, carry, _ = self._flat_sequence(sequence, state)
        out = self.native_sequence(tuple(inputs), carry, wanted)
        if out is None:
            return None
        batch = sequence.batch_size
        return {k: out[k].reshape(*batch, *out[k].shape[2:]) for k in wanted}

    # Which kernels exist for the class (estimators.backends decides when they run).
    step_kernel = sequence_kernel = training_kernel = False

    def kernel_components(self):
        """The objects whose equations the kernels also compute (motion, measurement models)
        and the tensors the step reads beyond :meth:`parameters`, or None where no kernel or
        whole-sequence form computes this configuration."""
        return None

    def fast_paths_apply(self) -> bool:
        """Whether the kernels and the whole-sequence form compute this configuration."""
        return self.kernel_components() is not None

    def native_sequence(self, inputs: tuple, carry: dict, wanted: Sequence | None = None) -> dict | None:
        """The whole sequence on the sequence kernel (``sequence_kernel``): ``inputs``
        ``[N, T, ...]`` (``is_init [N, T]``), ``carry`` the state to continue (``[N, ...]``, or
        empty); outputs ``[N, T, ...]`` (at least those in ``wanted``; None: all)."""
        return None

    def native_step(self, inputs: tuple, state: dict) -> dict | None:
        """The step on the step kernel (``step_kernel``, :mod:`estimators.ops`)."""
        return None

    def state_spec(self, batch_shape: Sequence[int], dtype, device) -> dict:
        """Leaf specs of this estimator's own outputs beyond the shared ones."""
        return {}

    def output_spec(
        self,
        batch_shape: Sequence[int],
        n_points: int,
        dtype: torch.dtype = torch.float32,
        device=None,
    ) -> Composite:
        """The spec of one step's outputs for ``batch_shape`` tracks and ``n_points`` points."""
        measurement = getattr(self, "measurement", None)
        return keys.output_spec(batch_shape, n_points, dtype, device, self.state_spec(batch_shape, dtype, device),
                                keys.MEASUREMENT_DIM if measurement is None else measurement.dim)

    def input_spec(self, batch_shape: Sequence[int], n_points: int, dtype: torch.dtype = torch.float32,
                   device=None) -> Composite:
        """The spec of one step's inputs (the measurement model's dimension and context keys)."""
        return keys.step_input_spec(batch_shape, n_points, dtype, device, getattr(self, "measurement", None))

    def run_sequence(self, sequence: TensorDictBase, state: TensorDictBase | None = None,
                     out_keys: Sequence | None = None) -> TensorDictBase:
        """Steps over the last batch dim of ``sequence``, carrying ``state_keys``; see
        :func:`~estimators.rollout.rollout`. Subclasses may override it with a faster path
        that gives the same result, and may skip work for outputs outside ``out_keys``
        (None: all of :attr:`out_keys`)."""
        wanted = self.out_keys if out_keys is None else list(out_keys)
        self._check_sequence(sequence, state)  # once for the whole sequence: no path checks a step again
        # estimators.backends decides which path runs; a path that cannot finish (an
        # unfactorable float32 posterior) leaves it to the steps.
        inputs, carry, _ = self._flat_sequence(sequence, state)
        path = backends.sequence_path(self, [*inputs, *carry.values()])
        fast = None
        if path == backends.SEQUENCE_KERNEL:
            fast = self._native_sequence(sequence, state, wanted)
        elif path in (backends.RECURSION, backends.RECURSION_OPERATOR):
            operator = path == backends.RECURSION_OPERATOR
            if backends.needs_gradient((), self.parameters()):
                fast = self._differentiable_sequence(sequence, state, wanted, operator)
            else:
                fast = self._whole_sequence_checked(sequence, state, wanted, operator)
        if fast is None and type(self).forward is Estimator.forward:
            fast = self._step_loop(sequence, state, wanted)
        if fast is not None:
            return TensorDict({k: fast[k] for k in wanted}, batch_size=sequence.batch_size, device=sequence.device)
        outputs, carried = [], state  # a subclass with its own forward keeps it, one tensordict a step
        for t in range(sequence.batch_size[-1]):
            step = sequence[..., t].select(*keys.STEP_INPUT_KEYS, *self.extra_in_keys, strict=False)
            if carried is not None:
                step.update(carried)
            out = self(step)
            carried = out.select(*self.state_keys)
            outputs.append(out.select(*wanted))
        return torch.stack(outputs, dim=sequence.batch_dims - 1)

    def _step_loop(self, sequence: TensorDictBase, state: TensorDictBase | None, wanted: list) -> dict:
        """The steps one by one on plain tensors (:meth:`_step_tensors`), the state carried in a
        dict: what a rollout costs beyond the steps themselves is one slice and one stack per key."""
        (z, R, mask, dt, is_init), carried, extras = self._flat_sequence(sequence, state)
        outputs = {k: [] for k in wanted}
        for t in range(z.shape[1]):
            step_state = {**carried, **{k: v[:, t] for k, v in extras.items()}}
            out = self._step_tensors((z[:, t], R[:, t], mask[:, t], dt[:, t], is_init[:, t]), step_state)
            carried = {k: out[k] for k in self.state_keys}
            for k in wanted:
                outputs[k].append(out[k])
        batch = sequence.batch_size
        return {k: torch.stack(v, 1).reshape(*batch, *v[0].shape[1:]) for k, v in outputs.items()}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state_keys = self.state_keys
        if self.validate:
            check_step_inputs(tensordict, state_keys, getattr(self, "measurement", None))
        state = {k: tensordict.get(k) for k in (*state_keys, *self.extra_in_keys) if tensordict.get(k, None) is not None}
        inputs = (
            tensordict.get(keys.MEASUREMENT_Z),
            tensordict.get(keys.MEASUREMENT_R),
            tensordict.get(keys.MEASUREMENT_MASK),
            tensordict.get(keys.DT),
            tensordict.get(keys.IS_INIT)[..., 0],
        )
        for key, value in self._step_tensors(inputs, state).items():
            tensordict.set(key, value)
        return tensordict

    def _step_tensors(self, inputs: tuple, state: dict) -> dict:
        """One step on plain tensors: the kernel where it serves, else :meth:`step` (compiled
        with ``compile``), its unfactorable float32 tracks redone in float64."""
        native = backends.step_path(self, [*inputs, *state.values()]) == backends.NATIVE
        outputs = self.native_step(inputs, state) if native else None
        if outputs is None:
            outputs = self._run_step(inputs, state)
            if self.float64_fallback and inputs[0].dtype != torch.float64:
                outputs = self._recompute_unfactorable(inputs, state, outputs)
        return outputs

    def _run_step(self, inputs: tuple, state: dict) -> dict:
        if not self.compile:
            return self.step(*inputs, state)
        if self._compiled_step is None:
            self._compiled_step = torch.compile(self.step, dynamic=False)
        try:
            return self._compiled_step(*inputs, state)
        except Exception as err:  # a missing compiler or an unsupported op: stay correct, warn once
            warnings.warn(f"{type(self).__name__}: torch.compile failed ({type(err).__name__}: {err}); running eager")
            self.compile = False
            return self.step(*inputs, state)

    def _recompute_unfactorable(self, inputs: tuple, state: dict, outputs: dict) -> dict:
        """Redo, in float64, the step of the tracks whose posterior is not factorable."""
        batch = outputs[keys.POSTERIOR_COVARIANCE].shape[:-2]
        if batch.numel() == 0:  # no tracks: nothing to repair
            return outputs
        bad = torch.zeros(batch, dtype=torch.bool, device=inputs[0].device)
        for key in self.factorable_keys:
            bad = bad | ~equations.is_positive_definite(outputs[key]).reshape(*batch, -1).all(-1)
        if not bad.any():
            return outputs

        def widen(t: Tensor) -> Tensor:
            t = t[bad]
            return t.double() if t.is_floating_point() else t

        redo = self.step(*(widen(t) for t in inputs), {k: widen(v) for k, v in state.items()})
        # With gradients, a bad track's float32 values (maybe inf or NaN) must not stay in the
        # graph: backward would multiply them by the zero gradient the repair leaves there
        # (0 * inf = NaN in every parameter's gradient). The outputs are then built from the
        # good tracks' own step, the float32 step of all left out.
        rebuild = torch.is_grad_enabled() and any(v.requires_grad for v in outputs.values())
        good = ~bad
        kept = self.step(*(t[good] for t in inputs), {k: v[good] for k, v in state.items()}) if rebuild and good.any() else None
        repaired = {}
        for key, value in outputs.items():
            whole = value.new_empty(value.shape) if rebuild else value.clone()
            if kept is not None:
                whole[good] = kept[key]
            whole[bad] = redo[key].to(value.dtype)
            repaired[key] = whole
        return repaired
