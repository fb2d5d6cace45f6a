"""A step with no real point is a pure prediction; for the IMM, μ = c̄ (the textbook)."""

import torch

from estimators import IMM, KalmanFilter, keys, rollout
from estimators.testing import random_sequence


def _with_missed_steps(seed):
    seq = random_sequence(batch=5, steps=12, n_points=2, dtype=torch.float64, seed=seed)
    seq[keys.MEASUREMENT_MASK][:, 4] = False
    seq[keys.MEASUREMENT_MASK][:, 7:9] = False
    return seq


def test_kalman_filter_missed_step_is_pure_prediction():
    seq = _with_missed_steps(3)
    kf = KalmanFilter().double()
    out = rollout(kf, seq)
    for t in (4, 7, 8):
        F, Q = kf.motion(seq[keys.DT][:, t])
        x_prev, P_prev = out[keys.POSTERIOR_STATE][:, t - 1], out[keys.POSTERIOR_COVARIANCE][:, t - 1]
        expected_x = (F @ x_prev[..., None])[..., 0]
        expected_P = F @ P_prev @ F.mT + Q
        torch.testing.assert_close(out[keys.POSTERIOR_STATE][:, t], expected_x, rtol=0, atol=1e-12)
        torch.testing.assert_close(out[keys.POSTERIOR_COVARIANCE][:, t], expected_P, rtol=0, atol=1e-10)
        torch.testing.assert_close(out[keys.PRIOR_STATE][:, t], out[keys.POSTERIOR_STATE][:, t])
        assert not out[keys.INNOVATION_MASK][:, t].any()
        assert (out[keys.INNOVATION_LOG_LIKELIHOOD][:, t] == 0).all()


def test_imm_missed_step_keeps_predicted_mode_probabilities():
    seq = _with_missed_steps(4)
    imm = IMM().double()
    out = rollout(imm, seq)
    transition = imm.transition_matrix
    for t in (4, 7, 8):
        mu_prev = out[keys.IMM_PROBABILITIES][:, t - 1]
        c_bar = mu_prev @ transition
        torch.testing.assert_close(out[keys.IMM_PRIOR_PROBABILITIES][:, t], c_bar, rtol=0, atol=1e-14)
        torch.testing.assert_close(out[keys.IMM_PROBABILITIES][:, t], c_bar, rtol=0, atol=1e-14)
        # With no update, posterior equals the combined prior.
        torch.testing.assert_close(out[keys.POSTERIOR_STATE][:, t], out[keys.PRIOR_STATE][:, t], rtol=0, atol=1e-12)
        torch.testing.assert_close(out[keys.POSTERIOR_COVARIANCE][:, t], out[keys.PRIOR_COVARIANCE][:, t], rtol=0, atol=1e-12)
    # A step with a detection does move μ away from c̄.
    assert not torch.allclose(out[keys.IMM_PROBABILITIES][:, 5], out[keys.IMM_PRIOR_PROBABILITIES][:, 5])
