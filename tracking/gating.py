"""Predict every track once, then gate: which detections each track's chi-square gate holds.

A scan's work in a tracker starts here. :func:`predict_tracks` gives every track's prior (a
Kalman filter's ``F x``, ``F P Fᵀ + Q``; an IMM's mixed and predicted modes), once.
:func:`gate` then finds the (track, detection) pairs whose squared Mahalanobis distance
``d² = νᵀ S⁻¹ ν`` is within the gate ``γ`` (the chi-square quantile of ``probability`` on the
measurement's dimension), with each pair's predicted measurement ``ẑ`` and innovation
covariance ``S = H P Hᵀ + R`` (the unscented transform's for an unscented filter; for an IMM
the moment-matched mixture over its modes, as its update computes it).

Computing ``d²`` for every pair costs O(N M); a coarse pre-gate first keeps only the pairs
whose positions are close: detection ``j``'s position (its measurement model's start
estimate), track ``i``'s predicted position, and the radius ``ρᵢ = √(γ (λ(Pᵢ) + λ_R)) + margin``
(``λ`` the largest eigenvalue of the position covariance, ``λ_R`` the largest over the
detections). Detections are bucketed in a grid of cells of the largest radius, and each track
looks in its own and the eight neighbouring cells: O(N + M + pairs). For a model whose first
two components are the position and whose ``h`` is linear (``Position``, ``PositionVelocity``)
no pair inside the gate is lost: the position block's ``d²`` bounds the whole's from below and
``|ν_p|² ≤ d² λ(S_p)``. A model whose predicted position lies off the centre (``VisibleFace``:
up to half the length) needs that distance as ``margin``; for a polar model the start
estimate's covariance is a linearisation, so give a margin or ``pre_gate=False``.

Example:
    >>> import torch
    >>> from estimators import IMM
    >>> imm = IMM()
    >>> state = {("imm", "probabilities"): torch.full((1, 4), 0.25),
    ...          ("imm", "state"): torch.zeros(1, 4, 6), ("imm", "covariance"): torch.eye(6).expand(1, 4, 6, 6)}
    >>> prediction = predict_tracks(imm, state, torch.tensor(0.1))
    >>> pairs = gate(imm, prediction, torch.tensor([[0.5, 0.0, 0.0, 0.0], [9.0, 9.0, 0.0, 0.0]]), torch.eye(4).expand(2, 4, 4))
    >>> pairs.track.tolist(), pairs.detection.tolist()    # the far detection is outside the gate
    ([0], [0])
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from estimators import IMM, KalmanFilter
from estimators import equations as eq


def predict_tracks(estimator, state, dt: Tensor) -> dict[str, Tensor]:
    """Every track's prior for the next scan, ``dt`` after the last (a scalar or ``[N]``).

    ``state`` holds the estimator's recurrent state of ``N`` tracks (what a step returns):
    ``("posterior", "state" | "covariance")`` for a Kalman filter, ``("imm", ...)`` for an IMM.
    Returns ``weights [N, r]`` (the predicted mode probabilities ``c̄``; one mode of weight 1 for
    a Kalman filter), ``states [N, r, 6]``, ``covariances [N, r, 6, 6]``, and their moment-matched
    ``state [N, 6]`` and ``covariance [N, 6, 6]``.
    """
    if isinstance(estimator, IMM):
        weights, states, covariances = estimator.mix_and_predict(state, dt)
    elif isinstance(estimator, KalmanFilter):
        x, P = estimator.predicted_moments(state, dt)
        weights, states, covariances = torch.ones_like(x[..., :1]), x.unsqueeze(-2), P.unsqueeze(-3)
    else:
        raise TypeError(f"predict_tracks: {type(estimator).__name__} has no Gaussian prior to gate with; expected a "
                        "KalmanFilter, an UnscentedKalmanFilter or an IMM")
    state_mean, covariance = eq.combine(weights, states, covariances)
    return {"weights": weights, "states": states, "covariances": covariances, "state": state_mean,
            "covariance": covariance}


@dataclass
class Gate:
    """The pairs inside the gate: ``track [K]``, ``detection [K]`` (indices), ``distance [K]``
    (``d²``), ``predicted [K, n]`` (``ẑ``), ``innovation_covariance [K, n, n]`` (``S``), the
    gate ``threshold`` (``γ``) and its ``probability`` (``P_G``)."""

    track: Tensor
    detection: Tensor
    distance: Tensor
    predicted: Tensor
    innovation_covariance: Tensor
    threshold: float
    probability: float = 0.99

    def components(self, n_tracks: int, n_detections: int):
        """The connected component of each track (``[:n_tracks]``) and each detection
        (``[n_tracks:]``) in the bipartite graph of the pairs, as a numpy array: tracks that share
        no candidate detection, directly or through others, never compete."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        track, detection = self.track.cpu().numpy(), self.detection.cpu().numpy()
        graph = coo_matrix((np.ones(len(track)), (track, n_tracks + detection)), shape=(n_tracks + n_detections,) * 2)
        return connected_components(graph, directed=False)[1]


def chi_square_quantile(probability: float, dof: int) -> float:
    """The ``probability`` quantile of the chi-square distribution with ``dof`` degrees of freedom."""
    if not 0 < probability < 1:
        raise ValueError(f"gate: probability must be in (0, 1), got {probability!r}")
    return _chi_square_quantile(float(probability), int(dof))


@functools.lru_cache(maxsize=64)
def _chi_square_quantile(probability: float, dof: int) -> float:
    from scipy.stats import chi2  # the tracking extra's dependency; its ppf costs ~0.4 ms a call

    return float(chi2.ppf(probability, dof))


def _largest_eigenvalue(covariance: Tensor) -> Tensor:
    return torch.linalg.eigvalsh(covariance[..., :2, :2]).amax(-1).clamp_min(0)


def _near_pairs(track_position: Tensor, radius: Tensor, detection_position: Tensor) -> tuple[Tensor, Tensor]:
    """The (track, detection) pairs within ``radius [N]`` of each other, through a grid of
    cells of the largest radius: each track looks in the 3 x 3 cells around its own."""
    cell = float(radius.max())
    if not cell > 0:
        cell = 1.0
    points = torch.cat([track_position, detection_position])
    low = torch.floor(points.min(0).values / cell) - 1
    track_cell = (torch.floor(track_position / cell) - low).long()
    detection_cell = (torch.floor(detection_position / cell) - low).long()
    height = int(torch.cat([track_cell, detection_cell])[:, 1].max()) + 2
    detection_key = detection_cell[:, 0] * height + detection_cell[:, 1]
    order = torch.argsort(detection_key)
    sorted_key = detection_key[order]
    shifts = torch.tensor([-1, 0, 1], device=track_cell.device)
    neighbours = ((track_cell[:, :1, None] + shifts[None, :, None]) * height
                  + track_cell[:, 1:, None] + shifts[None, None, :]).reshape(len(track_position), 9)
    start = torch.searchsorted(sorted_key, neighbours, side="left").reshape(-1)
    count = torch.searchsorted(sorted_key, neighbours, side="right").reshape(-1) - start
    track = torch.arange(len(track_position), device=count.device).repeat_interleave(9).repeat_interleave(count)
    first = torch.cumsum(count, 0) - count
    within = torch.arange(int(count.sum()), device=count.device) - first.repeat_interleave(count)
    detection = order[start.repeat_interleave(count) + within]
    near = (track_position[track] - detection_position[detection]).norm(dim=-1) <= radius[track]
    return track[near], detection[near]


def _predicted_measurement(estimator, states: Tensor, covariances: Tensor, R: Tensor, context: dict):
    """``ẑ [K, r, n]`` and ``S [K, r, n, n]`` per mode: linearised, or the unscented transform."""
    measurement, sigma_points = estimator.measurement, getattr(estimator, "sigma_points", None)
    if sigma_points is None:
        predicted, _, _, S = eq.linearised_measurement(states, covariances, R, measurement, context)
        return predicted, S
    predicted, _, S = eq.unscented_measurement(states, covariances, R, measurement, context, sigma_points)
    return predicted, S


def check_detections(measurement, z: Tensor, R: Tensor, context: dict) -> None:
    """A clear error for a scan's detections that ``measurement`` cannot take: the shapes of
    ``z [M, n]`` and ``R [M, n, n]``, a missing context entry, a NaN or inf."""
    if z.ndim != 2 or z.shape[-1] != measurement.dim:
        raise ValueError(f"detections: z must be [M, {measurement.dim}] ({', '.join(measurement.names)}), got {tuple(z.shape)}")
    if R.shape != (*z.shape, z.shape[-1]):
        raise ValueError(f"detections: R must be [M, {measurement.dim}, {measurement.dim}], got {tuple(R.shape)}")
    missing = [k for k in measurement.context_keys if k not in context]
    if missing:
        raise ValueError(f"detections: {type(measurement).__name__} needs the context entries {missing} ([M, k] per detection)")
    if not bool(torch.isfinite(z).all()):
        raise ValueError(f"detections: z holds NaN or inf at detection(s) {torch.nonzero(~torch.isfinite(z).all(-1)).flatten().tolist()}")


def gate(estimator, prediction: dict[str, Tensor], z: Tensor, R: Tensor, context: dict | None = None,
         probability: float = 0.99, pre_gate: bool = True, margin: float = 0.0) -> Gate:
    """The (track, detection) pairs inside the chi-square gate (module docstring).

    Args:
        estimator: the filter the tracks run (its measurement model, and its sigma points for
            an unscented filter).
        prediction: :func:`predict_tracks`'s result for ``N`` tracks.
        z ``[M, n]``, R ``[M, n, n]``: the scan's detections and their noise.
        context: the measurement model's per-detection entries (a radar's pose: ``[M, 3]``
            under ``("measurement", "sensor_pose")``).
        probability: the gate's probability of holding a track's own detection.
        pre_gate: the grid pre-gate first (False: every pair is computed exactly).
        margin: metres added to the pre-gate's radius (the model's offset of the predicted
            position from the centre).
    """
    measurement = estimator.measurement
    context = dict(context or {})
    check_detections(measurement, z, R, context)
    threshold = chi_square_quantile(probability, measurement.dim)
    states, covariances, weights = prediction["states"], prediction["covariances"], prediction["weights"]
    n_tracks, n_detections = states.shape[0], z.shape[0]
    empty = torch.zeros(0, dtype=torch.long, device=z.device)
    if n_tracks == 0 or n_detections == 0:
        return Gate(empty, empty, z.new_zeros(0), z.new_zeros(0, z.shape[-1]), z.new_zeros(0, *R.shape[-2:]), threshold,
                    probability)
    if pre_gate:
        start, start_covariance = measurement.initial_state(z, R, context)
        radius = (threshold * (_largest_eigenvalue(prediction["covariance"])
                               + _largest_eigenvalue(start_covariance).max())).sqrt() + margin
        track, detection = _near_pairs(prediction["state"][:, :2], radius, start[:, :2])
    else:
        track = torch.arange(n_tracks, device=z.device).repeat_interleave(n_detections)
        detection = torch.arange(n_detections, device=z.device).repeat(n_tracks)
    r = states.shape[1]
    over_modes = lambda t: t.unsqueeze(1).expand(t.shape[0], r, *t.shape[1:])  # noqa: E731
    predicted, S = _predicted_measurement(estimator, states[track], covariances[track], over_modes(R[detection]),
                                          {k: over_modes(v[detection]) for k, v in context.items()})
    mixture, S = eq.combine_measurements(measurement, weights[track], predicted, S)  # as the IMM's update
    residual = measurement.residual(z[detection], mixture)
    whitened = torch.linalg.solve_triangular(torch.linalg.cholesky(S), residual.unsqueeze(-1), upper=False)
    distance = whitened.square().sum((-2, -1))
    inside = distance <= threshold
    return Gate(track[inside], detection[inside], distance[inside], mixture[inside], S[inside], threshold, probability)
