"""PDA and JPDA: the Kalman filter's update equals Stone Soup's JPDA / PDA with its
PDAUpdater (an independent implementation); the IMM's reduces to its own update where one
detection is certain, and its mixture keeps the hypotheses' moments."""

from __future__ import annotations

import pytest
import torch

from estimators import IMM, ConstantVelocity, KalmanFilter, keys
from tracking import gate, predict_tracks
from tracking.gating import Gate
from tracking.probabilistic import association_probabilities, probabilistic_update
from tracking.updates import update_tracks


def _scene(seed: int, n: int = 4, m: int = 7):
    """Tracks close together (their gates share detections) and detections among them."""
    generator = torch.Generator().manual_seed(seed)
    states = torch.cat([torch.rand(n, 2, generator=generator, dtype=torch.float64) * 6,
                        torch.randn(n, 2, generator=generator, dtype=torch.float64), torch.zeros(n, 2, dtype=torch.float64)], -1)
    covariances = torch.diag_embed(torch.rand(n, 6, generator=generator, dtype=torch.float64) + 0.5)
    z = torch.cat([torch.rand(m, 2, generator=generator, dtype=torch.float64) * 6,
                   torch.randn(m, 2, generator=generator, dtype=torch.float64)], -1)
    R = torch.diag(torch.tensor([0.5, 0.5, 0.3, 0.3], dtype=torch.float64)).expand(m, 4, 4)
    return states, covariances, z, R


@pytest.mark.parametrize("joint", [True, False], ids=["jpda", "pda"])
@pytest.mark.parametrize("seed", range(4))
def test_kalman_update_equals_stone_soups(joint, seed):
    pytest.importorskip("stonesoup")
    from tests.tracking.stonesoup_mirror import stone_soup_probabilistic

    motion = ConstantVelocity(1.0)
    kf = KalmanFilter(motion).double()
    states, covariances, z, R = _scene(seed)
    settings = dict(detection_probability=0.9, clutter_density=0.02)
    prediction = predict_tracks(kf, {keys.POSTERIOR_STATE: states, keys.POSTERIOR_COVARIANCE: covariances},
                                torch.tensor(0.1, dtype=torch.float64))
    pairs = gate(kf, prediction, z, R, probability=0.95)
    out = probabilistic_update(kf, prediction, z, R, None, pairs, joint=joint, **settings)
    mean, covariance = stone_soup_probabilistic(motion, states, covariances, 0.1, z, R, gate_probability=0.95,
                                                joint=joint, **settings)
    assert len(pairs.track) > len(torch.unique(pairs.track))  # tracks with several detections
    if joint:
        assert len(pairs.detection) > len(torch.unique(pairs.detection))  # detections shared by tracks
    torch.testing.assert_close(out[keys.POSTERIOR_STATE], mean, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(out[keys.POSTERIOR_COVARIANCE], covariance, rtol=1e-8, atol=1e-8)


def test_joint_probabilities_sum_to_one_and_a_detection_is_not_counted_twice():
    # Two tracks, one detection in both gates: JPDA's joint hypotheses give it to one or none.
    pairs = Gate(torch.tensor([0, 1]), torch.tensor([0, 0]), torch.zeros(2), torch.zeros(2, 2),
                 torch.eye(2).expand(2, 2, 2), 9.21, 0.99)
    log_likelihood = torch.tensor([0.0, 0.0], dtype=torch.float64)
    miss, beta = association_probabilities(pairs, log_likelihood, 2, 1, 0.9, 0.5, 0.99, joint=True)
    w_miss, w_pair = 1 - 0.9 * 0.99, 0.9 / 0.5  # each track's miss and pair weight
    total = w_miss * w_miss + 2 * w_pair * w_miss  # both miss; track 0 takes it; track 1 takes it
    torch.testing.assert_close(beta, torch.full((2,), w_pair * w_miss / total, dtype=torch.float64))
    torch.testing.assert_close(miss + beta, torch.ones(2, dtype=torch.float64))
    pda_miss, pda_beta = association_probabilities(pairs, log_likelihood, 2, 1, 0.9, 0.5, 0.99, joint=False)
    torch.testing.assert_close(pda_beta, torch.full((2,), w_pair / (w_pair + w_miss), dtype=torch.float64))
    assert float(beta[0]) < float(pda_beta[0])  # sharing the detection lowers each track's claim


def test_imm_update_with_a_certain_detection_is_its_own_update():
    imm = IMM().double()
    states, covariances, z, R = _scene(7, n=3, m=3)
    states[:, 0] += 50.0 * torch.arange(3)  # far apart: each gate holds its own detection only
    z = states[:, :4] + 0.1  # one detection next to each track
    R = torch.eye(4, dtype=torch.float64).expand(3, 4, 4) * 0.01
    state = {keys.IMM_PROBABILITIES: torch.tensor([[0.4, 0.3, 0.2, 0.1]], dtype=torch.float64).expand(3, 4),
             keys.IMM_STATE: states[:, None].expand(3, 4, 6), keys.IMM_COVARIANCE: covariances[:, None].expand(3, 4, 6, 6)}
    prediction = predict_tracks(imm, state, torch.tensor(0.1, dtype=torch.float64))
    pairs = gate(imm, prediction, z, R)
    assert pairs.track.tolist() == pairs.detection.tolist() == [0, 1, 2]
    out = probabilistic_update(imm, prediction, z, R, None, pairs, detection_probability=1.0, clutter_density=1e-12)
    own = update_tracks(imm, prediction, z, R, None, torch.arange(3))
    for key in (keys.IMM_PROBABILITIES, keys.IMM_STATE, keys.IMM_COVARIANCE, keys.POSTERIOR_STATE):
        torch.testing.assert_close(out[key], own[key], rtol=1e-6, atol=1e-8)


def test_imm_mixture_keeps_the_moments_of_its_hypotheses():
    imm = IMM().double()
    states, covariances, z, R = _scene(3, n=2, m=5)
    state = {keys.IMM_PROBABILITIES: torch.full((2, 4), 0.25, dtype=torch.float64),
             keys.IMM_STATE: states[:, None].expand(2, 4, 6), keys.IMM_COVARIANCE: covariances[:, None].expand(2, 4, 6, 6)}
    prediction = predict_tracks(imm, state, torch.tensor(0.1, dtype=torch.float64))
    pairs = gate(imm, prediction, z, R)
    out = probabilistic_update(imm, prediction, z, R, None, pairs, detection_probability=0.9, clutter_density=0.05)
    miss, beta = out[("association", "miss")], out[("association", "pairs")]
    updated = update_tracks(imm, {k: v[pairs.track] for k, v in prediction.items()}, z, R, None, pairs.detection)
    for track in range(2):  # the overall mean: every hypothesis's posterior mean, weighted by β
        mine = pairs.track == track
        expected = miss[track] * prediction["state"][track] + (beta[mine, None] * updated[keys.POSTERIOR_STATE][mine]).sum(0)
        torch.testing.assert_close(out[keys.POSTERIOR_STATE][track], expected, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out[keys.IMM_PROBABILITIES].sum(-1), torch.ones(2, dtype=torch.float64))


def test_bad_settings_are_named():
    pairs = Gate(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long), torch.zeros(0), torch.zeros(0, 2),
                 torch.zeros(0, 2, 2), 9.21)
    with pytest.raises(ValueError, match="clutter_density must be a positive number"):
        association_probabilities(pairs, torch.zeros(0), 1, 0, 0.9, 0.0, 0.99)
    with pytest.raises(ValueError, match=r"detection_probability must be in \(0, 1\]"):
        association_probabilities(pairs, torch.zeros(0), 1, 0, 1.5, 1.0, 0.99)


@pytest.mark.parametrize("make", [KalmanFilter, IMM], ids=["kf", "imm"])
@pytest.mark.parametrize("n_detections", [0, 1], ids=["empty-scan", "outside-every-gate"])
def test_without_a_gated_detection_the_prior_passes_through(make, n_detections):
    estimator = make().double()
    state = {keys.POSTERIOR_STATE: torch.zeros(2, 6, dtype=torch.float64),
             keys.POSTERIOR_COVARIANCE: torch.eye(6, dtype=torch.float64).expand(2, 6, 6),
             keys.IMM_PROBABILITIES: torch.full((2, 4), 0.25, dtype=torch.float64),
             keys.IMM_STATE: torch.zeros(2, 4, 6, dtype=torch.float64),
             keys.IMM_COVARIANCE: torch.eye(6, dtype=torch.float64).expand(2, 4, 6, 6)}
    prediction = predict_tracks(estimator, state, torch.tensor(0.1, dtype=torch.float64))
    z = torch.full((n_detections, 4), 100.0, dtype=torch.float64)
    R = torch.eye(4, dtype=torch.float64).expand(n_detections, 4, 4)
    out = probabilistic_update(estimator, prediction, z, R, None, gate(estimator, prediction, z, R), 0.9, 1e-3)
    torch.testing.assert_close(out[keys.POSTERIOR_STATE], prediction["state"])
    torch.testing.assert_close(out[keys.POSTERIOR_COVARIANCE], prediction["covariance"])
    torch.testing.assert_close(out[("association", "miss")], torch.ones(2, dtype=torch.float64))
