"""Run any estimator over a ``[*B, T]`` sequence, one step at a time."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase

from estimators.base import Estimator


def rollout(estimator: Estimator, sequence: TensorDictBase, state: TensorDictBase | None = None,
            out_keys: Sequence | None = None) -> TensorDictBase:
    """Run ``estimator`` over the last batch dim of ``sequence`` and stack its outputs.

    Each step gets the step's inputs plus the estimator's ``state_keys`` from the previous
    step's outputs; a step with ``is_init`` true restarts that track, mid-sequence too.
    Calling ``estimator`` step by step and carrying the state yourself gives the same
    result: ``forward`` is one step. An estimator may run whole sequences faster
    (:meth:`~estimators.base.Estimator.run_sequence`, which this calls).

    Args:
        estimator: any :class:`~estimators.base.Estimator`.
        sequence: a tensordict with batch dims ``[*B, T]`` holding the step inputs of
            the schema; without ``state`` its first step must start every track.
        state: optional ``[*B]`` tensordict of the estimator's ``state_keys`` to continue
            from (the previous window's last step; detach it to truncate backpropagation).
        out_keys: the outputs wanted (default: all of the estimator's ``out_keys``); an
            estimator may skip the work of the others (KalmanNet's implied covariances,
            which a state loss does not read).

    Returns:
        A tensordict ``[*B, T]`` with the wanted outputs.

    Example:
        >>> import torch
        >>> from estimators import KalmanFilter, rollout
        >>> from estimators.testing import random_sequence
        >>> seq = random_sequence(batch=4, steps=10, n_points=2)
        >>> rollout(KalmanFilter(), seq)["posterior", "state"].shape
        torch.Size([4, 10, 6])
    """
    if sequence.batch_dims < 1:
        raise ValueError(f"sequence needs batch dims [*B, T], got batch_size {tuple(sequence.batch_size)}")
    if sequence.batch_size[-1] == 0:
        raise ValueError("sequence has no steps (T = 0)")
    if out_keys is not None:
        unknown = [k for k in out_keys if k not in estimator.out_keys]
        if unknown:
            raise ValueError(f"out_keys: {type(estimator).__name__} does not write {unknown}; it writes {estimator.out_keys}")
    return estimator.run_sequence(sequence, state, out_keys=out_keys)
