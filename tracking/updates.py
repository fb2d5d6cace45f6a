"""A track's start from one detection, and every track's update with the detection it was assigned.

Both are the filter's own: :func:`start_tracks` is its step's start (``initial_estimate`` of
one measurement, the IMM's modes at their initial probabilities), :func:`update_tracks` its
``update`` from the prior a tracker gated on, so nothing is predicted twice.

Example:
    >>> import torch
    >>> from estimators import KalmanFilter
    >>> started = start_tracks(KalmanFilter(), torch.tensor([[1.0, 2.0, 0.5, 0.0]]), torch.eye(4)[None])
    >>> started[("posterior", "state")].tolist()     # at the detection, the acceleration unknown (0)
    [[1.0, 2.0, 0.5, 0.0, 0.0, 0.0]]
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor

from estimators import IMM, KalmanFilter, keys
from estimators import equations as eq

STATE_KEYS = (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.IMM_PROBABILITIES, keys.IMM_STATE, keys.IMM_COVARIANCE)


def _per_detection(z: Tensor, R: Tensor, context: dict) -> tuple[Tensor, Tensor, dict]:
    """One point per row: ``[K, 1, n]`` as a step takes it."""
    return z.unsqueeze(-2), R.unsqueeze(-3), {k: v.unsqueeze(-2) for k, v in context.items()}


def recurrent_state(outputs: dict) -> dict[str, Tensor]:
    """The entries of a filter's outputs that the next scan's prediction reads."""
    return {k: outputs[k] for k in STATE_KEYS if k in outputs}


def start_tracks(estimator, z: Tensor, R: Tensor, context: dict | None = None) -> dict[str, Tensor]:
    """The recurrent state of one new track per detection (``z [M, n]``, ``R [M, n, n]``), as
    the filter's step starts a track from its first point."""
    context = dict(context or {})
    points, noise, point_context = _per_detection(z, R, context)
    mask = torch.ones(points.shape[:-1], dtype=torch.bool, device=z.device)
    state, covariance, _ = eq.initial_estimate(points, noise, mask, estimator.initial_acceleration_std**2,
                                               estimator.measurement, point_context)
    started = {keys.POSTERIOR_STATE: state, keys.POSTERIOR_COVARIANCE: covariance}
    if isinstance(estimator, IMM):
        r = len(estimator.models)
        started.update({keys.IMM_PROBABILITIES: estimator.initial_probabilities.to(z.dtype).expand(len(z), r),
                        keys.IMM_STATE: state.unsqueeze(-2).expand(len(z), r, 6),
                        keys.IMM_COVARIANCE: covariance.unsqueeze(-3).expand(len(z), r, 6, 6)})
    return started


def update_tracks(estimator, prediction: dict[str, Tensor], z: Tensor, R: Tensor, context: dict | None,
                  assignment: Tensor) -> dict:
    """Every track updated from its prior (``prediction``, :func:`~tracking.gating.predict_tracks`)
    with the detection ``assignment [N]`` gives it (-1: none, the prior passes through). Returns
    the filter's outputs for the ``N`` tracks: the schema's keys and its recurrent state."""
    context = dict(context or {})
    assigned = assignment >= 0
    index = assignment.clamp_min(0)
    if len(z) == 0:  # nothing to take: a placeholder point that no track updates with
        z, R = z.new_zeros(1, z.shape[-1]), torch.eye(z.shape[-1], dtype=z.dtype, device=z.device)[None]
        context = {k: v.new_zeros(1, v.shape[-1]) for k, v in context.items()}
    points, noise, point_context = _per_detection(z[index], R[index], {k: v[index] for k, v in context.items()})
    updates = assigned.unsqueeze(-1)
    if isinstance(estimator, IMM):
        return estimator.update(prediction["weights"], prediction["states"], prediction["covariances"], points, noise,
                                updates, point_context)
    if isinstance(estimator, KalmanFilter):
        return estimator.update(prediction["states"][:, 0], prediction["covariances"][:, 0], points, noise, updates,
                                point_context)
    raise TypeError(f"update_tracks: {type(estimator).__name__} is not a KalmanFilter, UnscentedKalmanFilter or IMM")


def with_measurement(estimator, measurement):
    """A view of ``estimator`` that takes ``measurement``'s detections: the same motion models,
    parameters and settings (shared, not copied), another measurement model. ``estimator``
    itself is left as it was."""
    view = copy.copy(estimator)
    view._modules = dict(estimator._modules)  # its own module table: the original keeps its model
    view.set_measurement(measurement)
    return view
