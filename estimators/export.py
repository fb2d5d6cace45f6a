"""Estimators as ``torch.export`` programs: one step, or a sequence of a fixed length, on plain
tensors, for a number of tracks chosen at run time.

A deployed filter runs without Python's tensordicts and without the input checks, whose
branches depend on the data: :class:`StepProgram` takes ``(z, R, mask, dt, is_init, *state)``
and returns the step's outputs in :attr:`StepProgram.output_keys` order, the state first.
Check inputs before they reach the program with :func:`estimators.validation.check_step_inputs`
where they come from an untrusted source. The traced equations are the torch reference
(the kernels step aside while tracing); the float32 repair of unfactorable tracks is kept, as
a ``torch.cond`` that recomputes the batch in float64 only when some track needs it. A new
track is one whose ``is_init`` is True; its state entries are ignored, so a pipeline starts
from :func:`fresh_state`.

Example:
    >>> import torch
    >>> from estimators import KalmanNet, export
    >>> from estimators.testing import random_sequence
    >>> knet = KalmanNet()
    >>> program = export.export_step(knet, n_points=2)
    >>> step = random_sequence(batch=7, steps=1, n_points=2)[:, 0]
    >>> outputs = program.module()(*export.step_inputs(step), *export.fresh_state(knet, 7))
    >>> outputs[0].shape                                   # the posterior state of 7 tracks
    torch.Size([7, 6])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from estimators import equations, keys
from estimators.base import Estimator

# Tracks the example inputs hold while tracing; any count >= 2 runs the program (export
# specialises sizes 0 and 1).
_EXAMPLE_TRACKS = 3


def step_inputs(step: TensorDictBase, estimator: Estimator | None = None) -> tuple[Tensor, ...]:
    """``(z, R, mask, dt, is_init)`` of one step's (or sequence's) tensordict, as the programs
    take them, then ``estimator``'s own inputs (:attr:`~Estimator.extra_in_keys`: a measurement
    model's context such as ``("measurement", "sensor_pose")``), in that order."""
    extra = () if estimator is None else tuple(step.get(k) for k in estimator.extra_in_keys)
    return (step.get(keys.MEASUREMENT_Z), step.get(keys.MEASUREMENT_R), step.get(keys.MEASUREMENT_MASK),
            step.get(keys.DT), step.get(keys.IS_INIT)[..., 0], *extra)


def fresh_state(estimator: Estimator, n_tracks: int, dtype: torch.dtype = torch.float32, device=None) -> tuple[Tensor, ...]:
    """Zero state of every :attr:`~Estimator.state_keys` entry for ``n_tracks`` tracks (a
    track with ``is_init`` True ignores it)."""
    shapes = _state_shapes(estimator, dtype)
    return tuple(torch.zeros(n_tracks, *shape, dtype=dtype if floating else torch.bool, device=device)
                 for shape, floating in shapes)


def _state_shapes(estimator: Estimator, dtype) -> list[tuple[tuple[int, ...], bool]]:
    """Each state entry's per-track shape and whether it is floating, from one eager step."""
    seq = example_sequence(estimator, 1, None, dtype)
    with torch.no_grad():
        out = estimator.step(*step_inputs(seq[:1, 0]), {k: seq[:1, 0].get(k) for k in estimator.extra_in_keys})
    return [(tuple(out[k].shape[1:]), out[k].is_floating_point()) for k in estimator.state_keys]


class StepProgram(nn.Module):
    """One step of ``estimator`` on plain tensors, traceable by ``torch.export``.

    Args:
        estimator: any :class:`~estimators.base.Estimator`; its parameters become the
            program's.

    Example:
        >>> import torch
        >>> from estimators import IMM
        >>> from estimators.export import StepProgram, fresh_state
        >>> program = StepProgram(IMM())
        >>> z, R = torch.zeros(4, 1, 4), torch.eye(4).expand(4, 1, 4, 4)
        >>> out = program(z, R, torch.ones(4, 1, dtype=torch.bool), torch.ones(4), torch.ones(4, dtype=torch.bool),
        ...               *fresh_state(IMM(), 4))
        >>> len(out) == len(program.output_keys)
        True
    """

    def __init__(self, estimator: Estimator) -> None:
        super().__init__()
        self.estimator = estimator
        state = list(estimator.state_keys)
        self.output_keys = state + [k for k in estimator.out_keys if k not in state]
        self.extra_keys = list(estimator.extra_in_keys)  # inputs after is_init, before the state

    def forward(self, z: Tensor, R: Tensor, mask: Tensor, dt: Tensor, is_init: Tensor, *rest: Tensor) -> tuple[Tensor, ...]:
        extra, state = rest[:len(self.extra_keys)], rest[len(self.extra_keys):]
        carried = {**dict(zip(self.estimator.state_keys, state)), **dict(zip(self.extra_keys, extra))}
        outputs = self.estimator.step(z, R, mask, dt, is_init, carried)
        if self.estimator.float64_fallback and z.dtype != torch.float64:
            if torch.compiler.is_compiling():  # traced: no data-dependent Python
                outputs = self._repaired(outputs, (z, R, mask, dt, is_init), carried)
            else:  # eager: the estimator's own repair, which redoes only the bad tracks
                outputs = self.estimator._recompute_unfactorable((z, R, mask, dt, is_init), carried, outputs)
        return tuple(outputs[k] for k in self.output_keys)

    def _repaired(self, outputs: dict, inputs: tuple, state: dict) -> dict:
        """The estimator's float64 repair as a graph: ``torch.cond`` on whether any track is
        unfactorable, the whole batch recomputed in float64 only then (the repaired tracks
        equal the estimator's, which recomputes only those)."""
        estimator = self.estimator
        bad = torch.zeros(outputs[keys.POSTERIOR_COVARIANCE].shape[:-2], dtype=torch.bool, device=inputs[0].device)
        for key in estimator.factorable_keys:
            bad = bad | ~equations.is_positive_definite(outputs[key]).reshape(*bad.shape, -1).all(-1)
        names = list(outputs)
        widen = lambda t: t.double() if t.is_floating_point() else t

        def repair(bad, *values):
            redo = estimator.step(*(widen(t) for t in inputs), {k: widen(v) for k, v in state.items()})
            return tuple(torch.where(bad.reshape(*bad.shape, *[1] * (v.dim() - bad.dim())), redo[k].to(v.dtype), v)
                         for k, v in zip(names, values))

        def keep(bad, *values):
            return tuple(v.clone() for v in values)

        repaired = torch.cond(bad.any(), repair, keep, (bad, *(outputs[k] for k in names)))
        return dict(zip(names, repaired))


class SequenceProgram(StepProgram):
    """``steps`` steps of ``estimator`` over ``[N, T, ...]`` inputs (T fixed when traced:
    the steps are unrolled), starting from :func:`fresh_state` or a carried state; outputs
    ``[N, T, ...]`` in :attr:`output_keys` order, then the final state.

    Example:
        >>> import torch
        >>> from estimators import KalmanFilter
        >>> from estimators.export import SequenceProgram, fresh_state
        >>> from estimators.testing import random_sequence
        >>> seq = random_sequence(batch=3, steps=5, n_points=2)
        >>> program = SequenceProgram(KalmanFilter())
        >>> out = program(seq["measurement", "z"], seq["measurement", "R"], seq["measurement", "mask"], seq["dt"],
        ...               seq["is_init"][..., 0], *fresh_state(KalmanFilter(), 3))
        >>> out[0].shape
        torch.Size([3, 5, 6])
    """

    def forward(self, z, R, mask, dt, is_init, *rest):
        extra, carried = rest[:len(self.extra_keys)], rest[len(self.extra_keys):]
        per_step = []
        for t in range(z.shape[1]):
            out = super().forward(z[:, t], R[:, t], mask[:, t], dt[:, t], is_init[:, t], *(e[:, t] for e in extra), *carried)
            carried = out[:len(self.estimator.state_keys)]
            per_step.append(out)
        return (*(torch.stack(values, 1) for values in zip(*per_step)), *carried)


def example_sequence(estimator: Estimator, n_points: int, steps: int | None, dtype,
                     tracks: int = _EXAMPLE_TRACKS, seed: int = 0) -> TensorDictBase:
    """Random inputs of the estimator's measurement model, ``[tracks, steps]`` (raw detections
    with their sensor poses for a radar model; the Cartesian points otherwise, with a sensor
    pose if it needs one), and the simulated truth the oracle reads."""
    from estimators.measurements import PositionVelocity, RadarDetection
    from estimators.testing import random_radar_sequence, random_sequence

    if isinstance(getattr(estimator, "measurement", None), RadarDetection):
        return random_radar_sequence(batch=tracks, steps=steps or 1, n_points=n_points, dtype=dtype, seed=seed)
    seq = random_sequence(batch=tracks, steps=steps or 1, n_points=n_points, dtype=dtype, seed=seed)
    dim = len(getattr(estimator, "measurement", PositionVelocity()).names)
    if dim < keys.MEASUREMENT_DIM:  # a model of the first components (Position): those of the points
        seq.set(keys.MEASUREMENT_Z, seq.get(keys.MEASUREMENT_Z)[..., :dim].contiguous())
        seq.set(keys.MEASUREMENT_R, seq.get(keys.MEASUREMENT_R)[..., :dim, :dim].contiguous())
    if keys.MEASUREMENT_SENSOR_POSE in estimator.extra_in_keys:
        seq.set(keys.MEASUREMENT_SENSOR_POSE, torch.zeros(*seq.batch_size, n_points, 3, dtype=dtype))
    return seq


def _example(estimator: Estimator, n_points: int, steps: int | None, dtype) -> tuple[Tensor, ...]:
    seq = example_sequence(estimator, n_points, steps, dtype)
    inputs = step_inputs(seq, estimator) if steps else step_inputs(seq[:, 0], estimator)
    return (*inputs, *fresh_state(estimator, _EXAMPLE_TRACKS, dtype))


def export_step(estimator: Estimator, n_points: int = 1, dtype: torch.dtype = torch.float32) -> torch.export.ExportedProgram:
    """``torch.export`` of :class:`StepProgram` with the number of tracks dynamic (the
    points per step and the dtype fixed)."""
    return _export(StepProgram(estimator), _example(estimator, n_points, None, dtype))


def export_sequence(estimator: Estimator, steps: int, n_points: int = 1,
                    dtype: torch.dtype = torch.float32) -> torch.export.ExportedProgram:
    """``torch.export`` of :class:`SequenceProgram` over ``steps`` steps, tracks dynamic."""
    return _export(SequenceProgram(estimator), _example(estimator, n_points, steps, dtype))


def _export(program: nn.Module, example: tuple[Tensor, ...]) -> torch.export.ExportedProgram:
    tracks = torch.export.Dim("tracks", min=1)
    shapes = tuple({0: tracks} for _ in example)
    shapes = (*shapes[:5], shapes[5:])  # *rest (context, then state) is one positional entry holding a tuple
    with torch.no_grad():
        return torch.export.export(program.eval(), example, dynamic_shapes=shapes)
