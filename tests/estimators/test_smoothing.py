"""The RTS smoother against filterpy's ``rts_smoother`` (an independent implementation), per
track, across a track's restart, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators import IMM, ConstantAcceleration, ConstantVelocity, KalmanFilter, UnscentedKalmanFilter, keys, rollout
from estimators.measurements import RadarDetection
from estimators.testing import random_radar_sequence, random_sequence


def _filterpy_smoothed(motion, out, sequence, track: int, steps: slice):
    from filterpy.kalman import rts_smoother

    # filterpy's module-level rts_smoother takes Fs[k], Qs[k] as the step from k to k + 1.
    dt = sequence.get(keys.DT)[track, steps][1:]
    Fs = np.stack([motion.double().transition(d).numpy() for d in dt] + [np.eye(6)])
    Qs = np.stack([motion.double().process_noise(d).numpy() for d in dt] + [np.eye(6)])
    x = out.get(keys.POSTERIOR_STATE)[track, steps].numpy()
    P = out.get(keys.POSTERIOR_COVARIANCE)[track, steps].numpy()
    smoothed_x, smoothed_P, _, _ = rts_smoother(x, P, Fs, Qs)
    return torch.as_tensor(smoothed_x), torch.as_tensor(smoothed_P)


@pytest.mark.parametrize("make, data", [
    (lambda: KalmanFilter(ConstantVelocity(1.0)), random_sequence),
    (lambda: KalmanFilter(ConstantAcceleration(0.5)), random_sequence),
    (lambda: UnscentedKalmanFilter(ConstantAcceleration(0.5), RadarDetection()), random_radar_sequence),
], ids=["kf-cv", "kf-ca", "ukf-radar"])
def test_smoother_equals_filterpys(make, data):
    estimator = make().double()
    sequence = data(batch=3, steps=30, n_points=2, dtype=torch.float64, seed=2)
    sequence[keys.IS_INIT][1, 12] = True  # track 1 restarts at step 12: two intervals
    out = rollout(estimator, sequence, smooth=True)
    for track, steps in ((0, slice(0, 30)), (1, slice(0, 12)), (1, slice(12, 30)), (2, slice(0, 30))):
        expected_x, expected_P = _filterpy_smoothed(estimator.motion, out, sequence, track, steps)
        torch.testing.assert_close(out.get(keys.SMOOTHED_STATE)[track, steps], expected_x, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(out.get(keys.SMOOTHED_COVARIANCE)[track, steps], expected_P, rtol=1e-9, atol=1e-9)


def test_smoothing_lowers_the_error_on_data_from_the_model():
    sequence = random_sequence(batch=256, steps=40, n_points=1, dtype=torch.float64, seed=4)
    out = rollout(KalmanFilter().double(), sequence, smooth=True, out_keys=[keys.POSTERIOR_STATE])
    truth = sequence.get(keys.TARGET_STATE)[..., :2]
    filtered = (out.get(keys.POSTERIOR_STATE)[..., :2] - truth).square().mean()
    smoothed = (out.get(keys.SMOOTHED_STATE)[..., :2] - truth).square().mean()
    assert float(smoothed) < 0.9 * float(filtered)
    assert set(out.keys(True, True)) == {keys.POSTERIOR_STATE, keys.SMOOTHED_STATE, keys.SMOOTHED_COVARIANCE}


def test_an_estimator_without_a_smoother_is_named():
    with pytest.raises(ValueError, match="IMM has no smoother"):
        rollout(IMM(), random_sequence(batch=2, steps=5), smooth=True)
