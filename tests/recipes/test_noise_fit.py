"""The position noise fitted on a training split: the scale that makes R describe the residual."""

import pytest
import torch

from estimators import PositionVelocity, VisibleFace, keys
from estimators.testing import random_sequence
from recipes.noise_fit import position_noise_scale, scale_position_noise

f64 = torch.float64


@pytest.mark.parametrize("claimed", [1.0, 0.25, 4.0], ids=["right", "a-quarter", "four-times"])
def test_the_fitted_scale_undoes_a_misstated_R(claimed):
    seq = random_sequence(batch=200, steps=20, n_points=1, dtype=f64, seed=2)
    seq[keys.MEASUREMENT_R] = seq[keys.MEASUREMENT_R] * claimed  # the truth's noise, misstated
    scale = position_noise_scale([seq[:100], seq[100:]], PositionVelocity())
    assert scale == pytest.approx(1 / claimed, rel=0.06)


def test_the_residual_is_taken_against_the_models_prediction():
    """Points on the visible face plus noise of R: against the face model the scale is about 1,
    against the centre it is much larger (the offset counts as noise)."""
    seq = random_sequence(batch=200, steps=20, n_points=1, dtype=f64, seed=4)
    truth = seq[keys.TARGET_STATE]
    seq[keys.MEASUREMENT_SENSOR_POSE] = torch.tensor([-80.0, -60.0, 0.0], dtype=f64).expand(200, 20, 1, 3).clone()
    face = VisibleFace(4.5, 1.8)
    seq[keys.MEASUREMENT_Z] = seq[keys.MEASUREMENT_Z] - truth[..., None, :4] + face.h(truth[..., None, :], {
        keys.MEASUREMENT_SENSOR_POSE: seq[keys.MEASUREMENT_SENSOR_POSE]})
    assert position_noise_scale([seq], face) == pytest.approx(1.0, rel=0.06)
    assert position_noise_scale([seq], PositionVelocity()) > 3


def test_scaling_keeps_R_a_covariance_and_the_velocity_block():
    seq = random_sequence(batch=4, steps=3, n_points=2, dtype=f64, seed=1)
    scaled = scale_position_noise(seq, 0.3)
    R, S = seq[keys.MEASUREMENT_R], scaled[keys.MEASUREMENT_R]
    torch.testing.assert_close(S[..., :2, :2], 0.3 * R[..., :2, :2])
    torch.testing.assert_close(S[..., 2:, 2:], R[..., 2:, 2:])
    torch.testing.assert_close(S[..., :2, 2:], 0.3**0.5 * R[..., :2, 2:])
    assert (torch.linalg.cholesky_ex(S).info == 0).all()
    assert seq[keys.MEASUREMENT_R] is R  # the input batch is left as it was


def test_no_step_to_fit_on_is_named():
    seq = random_sequence(batch=2, steps=3, n_points=1, dtype=f64)
    seq[keys.TARGET_MASK] = torch.zeros_like(seq[keys.TARGET_MASK])
    with pytest.raises(ValueError, match="no step with a point and a known true position"):
        position_noise_scale([seq], PositionVelocity())
