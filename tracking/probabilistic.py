"""Probabilistic data association: PDA and JPDA updates of every track at once, KF and IMM.

Each track's hypotheses are "missed" and one per detection its gate holds. With detection
probability ``P_D``, gate probability ``P_G`` and clutter density ``λ`` (false detections per
unit of measurement space), a miss weighs ``1 − P_D P_G`` and detection ``j``
``P_D N(νⱼ; 0, Sⱼ) / λ`` (Bar-Shalom, Daum & Huang 2009; the weights of Stone Soup's
``PDAHypothesiser``). PDA normalises each track's weights on their own; JPDA takes every joint
hypothesis of a connected group of tracks that shares detections (each track missed or given
one of its detections, no detection to two tracks), weighs it by the product of its tracks'
weights and gives each track's hypothesis the sum of the joint ones that contain it. A track
alone in its group is the same in both, and is computed for all such tracks at once; a group
of several tracks is enumerated.

The update is the moment-matched mixture of the hypotheses' posteriors: the prior for a miss,
the filter's own ``update`` with detection ``j`` for the others (every pair in one batched call).
For a Kalman filter this is the PDA update of Bar-Shalom's equations. For an IMM the mixture
``Σ_h β_h Σ_r μ_{r|h} N(x_{r|h}, P_{r|h})`` is reduced to one Gaussian per mode, with weight
``μ_r = Σ_h β_h μ_{r|h}`` (a miss keeps the predicted ``c̄_r``): the modes and their
probabilities the IMM carries on.

Example:
    >>> import torch
    >>> from estimators import KalmanFilter
    >>> from tracking import gate, predict_tracks
    >>> kf = KalmanFilter().double()
    >>> state = {("posterior", "state"): torch.zeros(1, 6, dtype=torch.float64),
    ...          ("posterior", "covariance"): torch.eye(6, dtype=torch.float64)[None]}
    >>> prediction = predict_tracks(kf, state, torch.tensor(0.1, dtype=torch.float64))
    >>> z = torch.tensor([[0.5, 0.0, 0.0, 0.0], [-0.5, 0.0, 0.0, 0.0]], dtype=torch.float64)
    >>> R = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    >>> pairs = gate(kf, prediction, z, R)
    >>> out = probabilistic_update(kf, prediction, z, R, None, pairs, 0.9, 1e-3)
    >>> round(float(out[("posterior", "state")][0, 0]), 6)   # two detections, symmetric: the mean stays
    0.0
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from estimators import IMM, keys
from estimators import equations as eq
from tracking.gating import Gate
from tracking.updates import update_tracks


def association_probabilities(pairs: Gate, log_likelihood: Tensor, n_tracks: int, n_detections: int,
                              detection_probability: float, clutter_density: float, gate_probability: float,
                              joint: bool = True) -> tuple[Tensor, Tensor]:
    """``β₀ [N]`` (each track's miss) and ``β [K]`` (each gated pair), from the pairs'
    ``log N(ν; 0, S)`` (module docstring); every track's ``β₀ + Σ β = 1``."""
    if not (0 < detection_probability <= 1 and 0 < gate_probability < 1):
        raise ValueError(f"association: detection_probability must be in (0, 1] and gate_probability in (0, 1), "
                         f"got {detection_probability!r}, {gate_probability!r}")
    if not (math.isfinite(clutter_density) and clutter_density > 0):
        raise ValueError(f"association: clutter_density must be a positive number, got {clutter_density!r}")
    dtype, device = log_likelihood.dtype, log_likelihood.device
    log_miss = torch.full((n_tracks,), math.log1p(-detection_probability * gate_probability), dtype=dtype, device=device)
    log_pair = math.log(detection_probability) - math.log(clutter_density) + log_likelihood
    # Each track on its own (PDA; JPDA for a track that shares no detection).
    # A per-track shift that keeps the exponentials finite.
    peak = torch.logaddexp(log_miss, torch.full_like(log_miss, -math.inf).scatter_reduce(
        0, pairs.track, log_pair, "amax", include_self=True))
    weight_sum = torch.exp(log_miss - peak).index_add(0, pairs.track, torch.exp(log_pair - peak[pairs.track]))
    miss = torch.exp(log_miss - peak) / weight_sum
    beta = torch.exp(log_pair - peak[pairs.track]) / weight_sum[pairs.track]
    if not joint or len(pairs.track) == 0:
        return miss, beta
    track, detection = pairs.track.cpu().numpy(), pairs.detection.cpu().numpy()
    label = pairs.components(n_tracks, n_detections)
    tracks_in = np.bincount(label[:n_tracks], minlength=label.max() + 1)
    shared = np.flatnonzero(tracks_in[label[track]] > 1)  # pairs of a group of several tracks
    if len(shared) == 0:
        return miss, beta
    miss, beta = miss.clone(), beta.clone()
    log_miss_np, log_pair_np = log_miss.double().cpu().numpy(), log_pair.double().cpu().numpy()
    for group in np.unique(label[track[shared]]):
        members = np.flatnonzero(label[:n_tracks] == group)
        options = [[(-1, -1, log_miss_np[t])] + [(k, detection[k], log_pair_np[k]) for k in np.flatnonzero(track == t)]
                   for t in members]
        miss_sum, pair_sum, total_sum = _enumerate_joint(options)
        miss[torch.as_tensor(members, device=device)] = torch.as_tensor(miss_sum / total_sum, dtype=dtype, device=device)
        ks = np.array(list(pair_sum), dtype=np.int64)
        beta[torch.as_tensor(ks, device=device)] = torch.as_tensor(np.array([pair_sum[k] for k in ks]) / total_sum,
                                                                  dtype=dtype, device=device)
    return miss, beta


def _enumerate_joint(options: list) -> tuple[np.ndarray, dict, float]:
    """Over every joint hypothesis of a group (each track one of its ``(pair, detection,
    log weight)`` options, no detection twice): the summed weight of those where each track
    misses, of those holding each pair, and of all (weights relative to the largest product)."""
    shift = sum(max(w for _, _, w in track_options) for track_options in options)
    miss_sum, pair_sum, total = np.zeros(len(options)), {}, 0.0
    chosen: list = []

    def visit(i: int, used: frozenset, log_weight: float) -> None:
        nonlocal total
        if i == len(options):
            weight = math.exp(log_weight - shift)
            total += weight
            for t, (k, _, _) in enumerate(chosen):
                if k < 0:
                    miss_sum[t] += weight
                else:
                    pair_sum[k] = pair_sum.get(k, 0.0) + weight
            return
        for k, d, w in options[i]:
            if k >= 0 and d in used:
                continue
            chosen.append((k, d, w))
            visit(i + 1, used | {d} if k >= 0 else used, log_weight + w)
            chosen.pop()

    visit(0, frozenset(), 0.0)
    for track_options in options:  # a pair no joint hypothesis holds gets weight 0
        for k, _, _ in track_options:
            if k >= 0:
                pair_sum.setdefault(k, 0.0)
    return miss_sum, pair_sum, total


def _reduce(weights: Tensor, group: Tensor, means: Tensor, covariances: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Per group (``group [H]`` in ``0..n-1``): the weight, mean and covariance of the mixture of
    ``weights [H]``-weighted Gaussians ``means [H, d]``, ``covariances [H, d, d]``."""
    total = weights.new_zeros(n).index_add(0, group, weights)
    safe = total.clamp_min(torch.finfo(weights.dtype).tiny)
    mean = means.new_zeros(n, means.shape[-1]).index_add(0, group, weights[:, None] * means) / safe[:, None]
    deviation = means - mean[group]
    spread = covariances + deviation[:, :, None] * deviation[:, None, :]
    covariance = covariances.new_zeros(n, *covariances.shape[-2:]).index_add(
        0, group, weights[:, None, None] * spread) / safe[:, None, None]
    return total, mean, covariance


def probabilistic_update(estimator, prediction: dict[str, Tensor], z: Tensor, R: Tensor, context: dict | None,
                         pairs: Gate, detection_probability: float, clutter_density: float, joint: bool = True) -> dict:
    """Every track's PDA (``joint=False``) or JPDA update from its prior (module docstring): its
    recurrent state, posterior included, and ``("association", "miss")`` (``β₀ [N]``) and
    ``("association", "pairs")`` (``β [K]``)."""
    context = dict(context or {})
    n = prediction["states"].shape[0]
    # The hypotheses: each track's miss (its prior), then each gated pair's update (none: no rows).
    updated = update_tracks(estimator, {k: v[pairs.track] for k, v in prediction.items()}, z, R, context, pairs.detection)
    miss, beta = association_probabilities(pairs, updated[keys.INNOVATION_LOG_LIKELIHOOD][:, 0], n, len(z),
                                           detection_probability, clutter_density, pairs.probability, joint)
    weights, group = torch.cat([miss, beta]), torch.cat([torch.arange(n, device=miss.device), pairs.track])
    if isinstance(estimator, IMM):
        r = prediction["states"].shape[1]
        mode_weights = weights[:, None] * torch.cat([prediction["weights"], updated[keys.IMM_PROBABILITIES]])  # [H, r]
        states = torch.cat([prediction["states"], updated[keys.IMM_STATE]])
        covariances = torch.cat([prediction["covariances"], updated[keys.IMM_COVARIANCE]])
        mode_group = (group[:, None] * r + torch.arange(r, device=miss.device)).reshape(-1)
        probability, mode_state, mode_covariance = _reduce(mode_weights.reshape(-1), mode_group, states.reshape(-1, 6),
                                                           covariances.reshape(-1, 6, 6), n * r)
        probability = probability.reshape(n, r)
        mode_state, mode_covariance = mode_state.reshape(n, r, 6), mode_covariance.reshape(n, r, 6, 6)
        posterior_state, posterior_covariance = eq.combine(probability, mode_state, mode_covariance)
        state = {keys.IMM_PROBABILITIES: probability, keys.IMM_STATE: mode_state, keys.IMM_COVARIANCE: mode_covariance}
    else:
        states = torch.cat([prediction["state"], updated[keys.POSTERIOR_STATE]])
        covariances = torch.cat([prediction["covariance"], updated[keys.POSTERIOR_COVARIANCE]])
        _, posterior_state, posterior_covariance = _reduce(weights, group, states, covariances, n)
        state = {}
    return {**state, keys.POSTERIOR_STATE: posterior_state, keys.POSTERIOR_COVARIANCE: posterior_covariance,
            ("association", "miss"): miss, ("association", "pairs"): beta}

