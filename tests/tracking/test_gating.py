"""Gating: the predicted measurement and S of every pair equal what the filter's own update
computes for that detection; the grid pre-gate loses no pair inside the gate."""

from __future__ import annotations

import pytest
import torch

from estimators import IMM, KalmanFilter, KalmanNet, UnscentedKalmanFilter, keys, rollout
from estimators.measurements import RadarDetection
from estimators.testing import random_radar_sequence, random_sequence
from tracking import gate, predict_tracks
from tracking.gating import _near_pairs

STATE_KEYS = (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.IMM_PROBABILITIES, keys.IMM_STATE, keys.IMM_COVARIANCE)


def _last_scan(estimator, sequence):
    """The state after all but the last step, the last step's inputs and the filter's own
    innovation of its first point there."""
    out = rollout(estimator, sequence)
    state = {k: out.get(k)[:, -2] for k in STATE_KEYS if k in out.keys(True)}
    last = sequence[:, -1]
    context = {k: last.get(k)[:, 0] for k in estimator.measurement.context_keys}
    usable = last.get(keys.MEASUREMENT_MASK)[:, 0] & out.get(keys.INNOVATION_MASK)[:, -1, 0]
    return (state, last.get(keys.DT), last.get(keys.MEASUREMENT_Z)[:, 0], last.get(keys.MEASUREMENT_R)[:, 0], context,
            out.get(keys.INNOVATION_RESIDUAL)[:, -1, 0], out.get(keys.INNOVATION_COVARIANCE)[:, -1, 0], usable)


FILTERS = [
    (lambda: KalmanFilter(), random_sequence),
    (lambda: IMM(), random_sequence),
    (lambda: KalmanFilter(measurement=RadarDetection()), random_radar_sequence),
    (lambda: UnscentedKalmanFilter(measurement=RadarDetection()), random_radar_sequence),
    (lambda: IMM(measurement=RadarDetection()), random_radar_sequence),
]


@pytest.mark.parametrize("make, data", FILTERS, ids=["kf", "imm", "ekf-radar", "ukf-radar", "imm-radar"])
def test_each_pair_is_the_filters_own_innovation(make, data):
    estimator = make().double()
    sequence = data(batch=12, steps=8, n_points=1, dtype=torch.float64, seed=3)
    state, dt, z, R, context, residual, S, usable = _last_scan(estimator, sequence)
    prediction = predict_tracks(estimator, state, dt)
    pairs = gate(estimator, prediction, z, R, context, probability=1 - 1e-12, pre_gate=False)
    own = pairs.track == pairs.detection
    expected = (residual[:, None, :] @ torch.linalg.solve(S, residual[:, :, None]))[:, 0, 0]
    inside = usable & (expected <= pairs.threshold)
    assert int(inside.sum()) >= 6  # most tracks' own detection is in the gate
    keep = inside[pairs.track[own]]
    track = pairs.track[own][keep]
    assert sorted(track.tolist()) == torch.nonzero(inside).flatten().tolist()
    torch.testing.assert_close(pairs.innovation_covariance[own][keep], S[track], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(pairs.distance[own][keep], expected[track], rtol=1e-9, atol=1e-9)

@pytest.mark.parametrize("make", [KalmanFilter, IMM], ids=["kf", "imm"])
def test_pre_gate_keeps_every_pair_inside_the_gate(make):
    generator = torch.Generator().manual_seed(0)
    n = 300
    estimator = make().double()
    x = torch.cat([torch.rand(n, 2, generator=generator, dtype=torch.float64) * 150,
                   torch.randn(n, 2, generator=generator, dtype=torch.float64) * 5, torch.zeros(n, 2, dtype=torch.float64)], -1)
    P = torch.diag_embed(torch.rand(n, 6, generator=generator, dtype=torch.float64) * 4 + 0.5)
    state = ({keys.POSTERIOR_STATE: x, keys.POSTERIOR_COVARIANCE: P} if make is KalmanFilter else
             {keys.IMM_PROBABILITIES: torch.full((n, 4), 0.25, dtype=torch.float64),
              keys.IMM_STATE: x[:, None].expand(n, 4, 6), keys.IMM_COVARIANCE: P[:, None].expand(n, 4, 6, 6)})
    prediction = predict_tracks(estimator, state, torch.tensor(0.1, dtype=torch.float64))
    z = torch.cat([torch.rand(2 * n, 2, generator=generator, dtype=torch.float64) * 150,
                   torch.randn(2 * n, 2, generator=generator, dtype=torch.float64) * 5], -1)
    R = torch.eye(4, dtype=torch.float64).expand(2 * n, 4, 4) * 2.0
    exact = gate(estimator, prediction, z, R, pre_gate=False)
    fast = gate(estimator, prediction, z, R)
    assert len(exact.track) > 50  # a scene with real candidates
    key = lambda g: sorted(zip(g.track.tolist(), g.detection.tolist()))  # noqa: E731
    assert key(fast) == key(exact)


def test_grid_finds_every_pair_within_the_radius():
    generator = torch.Generator().manual_seed(1)
    tracks, detections = torch.rand(500, 2, generator=generator) * 1000, torch.rand(800, 2, generator=generator) * 1000
    radius = torch.rand(500, generator=generator) * 30
    track, detection = _near_pairs(tracks, radius, detections)
    brute = torch.nonzero(torch.cdist(tracks, detections) <= radius[:, None])
    assert sorted(zip(track.tolist(), detection.tolist())) == sorted(map(tuple, brute.tolist()))
    assert len(track) < 0.01 * 500 * 800  # the grid looked at few pairs, not all


def test_bad_input_names_what_is_wrong():
    kf = KalmanFilter()
    state = {keys.POSTERIOR_STATE: torch.zeros(2, 6), keys.POSTERIOR_COVARIANCE: torch.eye(6).expand(2, 6, 6)}
    prediction = predict_tracks(kf, state, torch.tensor(0.1))
    with pytest.raises(ValueError, match=r"z must be \[M, 4\]"):
        gate(kf, prediction, torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2))
    with pytest.raises(ValueError, match=r"NaN or inf at detection\(s\) \[1\]"):
        gate(kf, prediction, torch.tensor([[0.0] * 4, [float("nan")] * 4]), torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match="needs the context entries"):
        radar = KalmanFilter(measurement=RadarDetection())
        gate(radar, predict_tracks(radar, state, torch.tensor(0.1)), torch.zeros(1, 3), torch.eye(3)[None])
    with pytest.raises(TypeError, match="KalmanNet has no Gaussian prior"):
        predict_tracks(KalmanNet(), state, torch.tensor(0.1))
    empty = gate(kf, prediction, torch.zeros(0, 4), torch.zeros(0, 4, 4))
    assert len(empty.track) == 0
