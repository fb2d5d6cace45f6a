"""The Kalman filter's and the IMM's step and sequence operators (``kalmanbench::filter_step``,
``filter_sequence``): their calls from the schema's tensors and their fake implementations.

Example:
    >>> from estimators.ops import filters
    >>> filters.output_names(imm=False)[:2]
    [('prior', 'state'), ('prior', 'covariance')]
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from estimators import keys
from estimators.ops import library


@lru_cache(maxsize=1)  # once per process, however often the library is (re)loaded
def register() -> None:
    """The filter operators' output shapes, for torch.compile, torch.export and opcheck."""

    def filter_outputs(z, kinds, transition, time: tuple) -> list[Tensor]:
        n, points, r = z.shape[0], z.shape[len(time) + 1], len(kinds)
        new = lambda *shape, dtype=z.dtype: z.new_empty((*time, *shape), dtype=dtype)
        out = [new(n, 6), new(n, 6, 6), new(n, 6), new(n, 6, 6), new(n, points, 4), new(n, points, 4, 4), new(n, points),
               new(n, points, dtype=torch.bool)]
        if transition is not None:
            out += [new(n, r), new(n, r), new(n, r, 6), new(n, r, 6, 6)]
        return out

    @torch.library.register_fake("kalmanbench::filter_step")
    def _(z, R, mask, dt, is_init, probabilities, state, covariance, kinds, turn_rates, noise_variances, transition,
          initial_probabilities, initial_acceleration_variance, fallback):
        return filter_outputs(z, kinds, transition, ())

    @torch.library.register_fake("kalmanbench::filter_sequence")
    def _(z, R, mask, dt, is_init, probabilities, state, covariance, kinds, turn_rates, noise_variances, transition,
          initial_probabilities, initial_acceleration_variance, fallback, keep=()):
        out = filter_outputs(z, kinds, transition, (z.shape[1],))
        return [t if not keep or k else t.narrow(0, 0, 0) for t, k in zip(out, keep or [True] * len(out))]


def flat(t: Tensor, batch: int, *shape: int) -> Tensor:
    return t.reshape(batch, *shape).contiguous()


def run_step(
    models,
    z: Tensor,
    R: Tensor,
    mask: Tensor,
    dt: Tensor,
    is_init: Tensor,
    initial_acceleration_variance: float,
    fallback: bool,
    previous: dict,
    transition: Tensor | None = None,
    initial_probabilities: Tensor | None = None,
) -> dict:
    """One KF step (``transition is None``, one model) or IMM step, on the kernel.

    Args:
        models: the motion models (one for the KF).
        z, R, mask, dt, is_init: the step inputs, ``[*B, P, 4]``, ``[*B, P, 4, 4]``, ``[*B, P]``,
            ``[*B]``, ``[*B]``.
        fallback: repair unfactorable float32 tracks in float64 (float64 needs no repair).
        previous: the previous step's state keys (empty where every track starts here).
        transition, initial_probabilities: the IMM's Markov matrix and start probabilities.

    Returns:
        The step's outputs keyed as the torch path's ``step``.
    """
    batch_shape, points = z.shape[:-2], z.shape[-2]
    n = batch_shape.numel()
    inputs = (flat(z, n, points, 4), flat(R, n, points, 4, 4), flat(mask, n, points), flat(dt, n), flat(is_init, n))
    outputs = torch.ops.kalmanbench.filter_step(*inputs, *_state_and_tables(
        models, n, initial_acceleration_variance, fallback, previous, transition, initial_probabilities))
    result = {name: t.reshape(*batch_shape, *t.shape[1:]) for name, t in zip(output_names(transition is not None), outputs)}
    return {**result, keys.POSTERIOR_COVARIANCE_KNOWN: all_known(result[keys.POSTERIOR_COVARIANCE].shape)}


def run_sequence(models, z: Tensor, R: Tensor, mask: Tensor, dt: Tensor, is_init: Tensor, initial_acceleration_variance: float,
                 fallback: bool, previous: dict, transition: Tensor | None = None,
                 initial_probabilities: Tensor | None = None, wanted=None) -> dict:
    """:func:`run_step` over whole sequences in one call (``kalmanbench::filter_sequence``):
    ``z [N, T, P, 4]``, ``R [N, T, P, 4, 4]``, ``mask [N, T, P]``, ``dt`` and ``is_init
    [N, T]``; the outputs ``[N, T, ...]`` (views of the operator's time-major outputs), only
    those in ``wanted`` (None: all); the others are computed but never stored over time."""
    n, imm = z.shape[0], transition is not None
    names = output_names(imm)
    wanted = set(names if wanted is None else wanted)
    keep = [name in wanted for name in names]
    inputs = [t.contiguous() for t in (z, R, mask, dt, is_init)]  # [N, T, ...]: the operator copies tiles of them
    outputs = torch.ops.kalmanbench.filter_sequence(*inputs, *_state_and_tables(
        models, n, initial_acceleration_variance, fallback, previous, transition, initial_probabilities), keep)
    kept = {name: t.transpose(0, 1) for name, t, k in zip(names, outputs, keep) if k}
    kept[keys.POSTERIOR_COVARIANCE_KNOWN] = all_known((n, z.shape[1], 6, 6))
    return kept


def _state_and_tables(models, n: int, initial_acceleration_variance, fallback, previous, transition, initial_probabilities) -> list:
    """The operators' arguments after the inputs: the carried state and the models' tables."""
    imm, r = transition is not None, len(models)
    has_state = (keys.IMM_PROBABILITIES if imm else keys.POSTERIOR_STATE) in previous
    slots = (r,) if imm else ()
    probabilities = flat(previous[keys.IMM_PROBABILITIES], n, r) if has_state and imm else None
    state = flat(previous[keys.IMM_STATE if imm else keys.POSTERIOR_STATE], n, *slots, 6) if has_state else None
    covariance = flat(previous[keys.IMM_COVARIANCE if imm else keys.POSTERIOR_COVARIANCE], n, *slots, 6, 6) if has_state else None
    as_table = lambda t: None if t is None else t.detach().to("cpu", torch.float64).contiguous()
    kinds, turn_rates, noise_stds = zip(*(m.kernel_args() for m in models))  # the models say what they are
    noise_variances = torch.stack(noise_stds).to("cpu", torch.float64) ** 2
    return [probabilities, state, covariance, list(kinds), list(turn_rates), noise_variances, as_table(transition),
            as_table(initial_probabilities), initial_acceleration_variance, fallback]


def output_names(imm: bool) -> list:
    """The filter operators' outputs, in order, under the schema's keys."""
    names = [keys.PRIOR_STATE, keys.PRIOR_COVARIANCE, keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.INNOVATION_RESIDUAL,
             keys.INNOVATION_COVARIANCE, keys.INNOVATION_LOG_LIKELIHOOD, keys.INNOVATION_MASK]
    return names + ([keys.IMM_PRIOR_PROBABILITIES, keys.IMM_PROBABILITIES, keys.IMM_STATE, keys.IMM_COVARIANCE] if imm else [])


def all_known(shape, device=None) -> Tensor:
    """A Kalman filter or IMM knows every entry of its covariance: one broadcast flag, no memory."""
    return torch.ones((), dtype=torch.bool, device=device).expand(shape)


library.on_load(register)
