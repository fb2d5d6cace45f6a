"""Run any estimator over a ``[*B, T]`` sequence, one step at a time."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase

from estimators import keys
from estimators.base import Estimator


def rollout(estimator: Estimator, sequence: TensorDictBase, state: TensorDictBase | None = None,
            out_keys: Sequence | None = None, smooth: bool = False) -> TensorDictBase:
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
        smooth: also the fixed-interval smoother's ``("smoothed", "state" | "covariance")``
            from the whole sequence: the RTS smoother of a Kalman filter or its unscented form
            (:func:`~estimators.smoothing.rts_smooth`), the two-pass smoother of an IMM
            (:func:`~estimators.smoothing.imm_smooth`, with ``("smoothed", "imm_probabilities")``).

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
    if not smooth:
        return estimator.run_sequence(sequence, state, out_keys=out_keys)
    from estimators.imm import IMM
    from estimators.kalman import KalmanFilter
    from estimators.smoothing import imm_smooth, rts_smooth

    if isinstance(estimator, KalmanFilter):
        needed = (keys.PRIOR_STATE, keys.PRIOR_COVARIANCE, keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE)
    elif isinstance(estimator, IMM):
        needed = (keys.IMM_PROBABILITIES, keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE)
    else:
        raise ValueError(f"rollout(smooth=True): {type(estimator).__name__} has no smoother; the RTS smoother is the "
                         "KalmanFilter's (and UnscentedKalmanFilter's), the two-pass smoother the IMM's")
    wanted = None if out_keys is None else list(dict.fromkeys([*out_keys, *needed]))
    outputs = estimator.run_sequence(sequence, state, out_keys=wanted)
    if isinstance(estimator, IMM):
        smoothed_state, smoothed_covariance, smoothed_modes = imm_smooth(estimator, outputs, sequence)
        outputs = outputs.set(keys.SMOOTHED_IMM_PROBABILITIES, smoothed_modes)
    else:
        smoothed_state, smoothed_covariance = rts_smooth(estimator.motion, outputs, sequence)
    outputs = outputs.set(keys.SMOOTHED_STATE, smoothed_state).set(keys.SMOOTHED_COVARIANCE, smoothed_covariance)
    added = [k for k in (keys.SMOOTHED_STATE, keys.SMOOTHED_COVARIANCE, keys.SMOOTHED_IMM_PROBABILITIES) if k in outputs.keys(True)]
    return outputs if out_keys is None else outputs.select(*out_keys, *added)
