"""The R test's per-aspect statistics on cases whose answer is known."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from estimators import PositionVelocity, VisibleFace, keys
from recipes.r_test import aspect_table

F64 = torch.float64


def _batch(headings_deg, measured):
    """One step per track: a target 20 m ahead of a sensor at the origin, at 10 m/s along each
    heading; its fused point ``measured(truth, pose)``."""
    heading = torch.deg2rad(torch.tensor(headings_deg, dtype=F64))
    n = len(headings_deg)
    truth = torch.zeros(n, 1, 6, dtype=F64)
    truth[:, 0, 0] = 20.0
    truth[:, 0, 2], truth[:, 0, 3] = 10 * heading.cos(), 10 * heading.sin()
    pose = torch.zeros(n, 1, 1, 3, dtype=F64)
    z = measured(truth, pose[:, :, 0])[:, :, None]
    return TensorDict({keys.MEASUREMENT_Z: z, keys.MEASUREMENT_R: torch.eye(4, dtype=F64).expand(n, 1, 1, 4, 4),
                       keys.MEASUREMENT_MASK: torch.ones(n, 1, 1, dtype=torch.bool), keys.MEASUREMENT_SENSOR_POSE: pose,
                       keys.TARGET_STATE: truth, keys.TARGET_MASK: torch.ones(n, 1, 6, dtype=torch.bool)}, batch_size=[n, 1])


def test_the_visible_face_offset_is_measured_per_aspect_and_explained_by_the_model():
    face = VisibleFace(4.0, 2.0)
    batch = _batch([0.0, 10.0, 95.0, 100.0, 180.0], lambda x, pose: face.h(x, {keys.MEASUREMENT_SENSOR_POSE: pose}))
    table = {row["aspect_deg"]: row for row in aspect_table([batch], face, position_scale=0.25)["bins"]}
    assert table["0-30"]["count"] == 2 and table["90-120"]["count"] == 2 and table["150-180"]["count"] == 1
    assert table["30-60"]["count"] == 0 and "mean_radial" not in table["30-60"]
    end_on = table["150-180"]  # seen from the front: half the length nearer the sensor
    assert end_on["mean_radial"] == pytest.approx(-2.0, rel=0.01)
    for row in (table["0-30"], table["90-120"], end_on):
        assert row["model_offset_radial"] == pytest.approx(row["mean_radial"], abs=1e-12)  # the model explains it all
        assert abs(row["left_mean_radial"]) < 1e-12 and row["left_std_radial"] < 1e-12
        assert abs(row["mean_tangential"]) < 1e-9
        assert row["R_std_radial"] == pytest.approx(1.0) and row["model_R_std_radial"] == pytest.approx(0.5)
    side = table["90-120"]  # seen from the side: about half the width
    assert -1.1 < side["mean_radial"] < -0.9


def test_a_centre_point_model_leaves_the_offset_and_a_white_error_has_none():
    face = VisibleFace(4.0, 2.0)
    biased = _batch([0.0] * 4, lambda x, pose: face.h(x, {keys.MEASUREMENT_SENSOR_POSE: pose}))
    row = aspect_table([biased], PositionVelocity())["bins"][0]
    assert row["model_offset_radial"] == 0 and row["left_mean_radial"] == pytest.approx(row["mean_radial"])
    g = torch.Generator().manual_seed(0)
    white = _batch([float(h) for h in torch.rand(4000, generator=g, dtype=F64) * 180],
                   lambda x, pose: x[..., :4] + torch.randn(*x.shape[:-1], 4, generator=g, dtype=F64))
    for row in aspect_table([white], PositionVelocity())["bins"]:
        assert abs(row["mean_radial"]) < 5 / math.sqrt(row["count"]) and abs(row["std_radial"] - 1) < 0.1


def test_without_a_sensor_pose_or_moving_targets_it_says_so():
    batch = _batch([0.0], lambda x, pose: x[..., :4])
    with pytest.raises(ValueError, match="sensor_pose"):
        aspect_table([batch.exclude(keys.MEASUREMENT_SENSOR_POSE)], PositionVelocity())
    batch[keys.TARGET_STATE][..., 2:4] = 0.0
    with pytest.raises(ValueError, match="moving target"):
        aspect_table([batch], PositionVelocity())


def test_nees_by_aspect_of_a_consistent_filter_is_chi_square_in_every_bin():
    """Point targets whose measurements are truth plus noise from R, a KF with the truth's
    motion model: NEES about 4 overall and in the bins, the bins' shares summing to 1, and the
    5% largest values carrying the χ²(4) share, E[X; X > q₀.₉₅] / E[X] = P(χ²₆ > 9.488) ≈ 0.148
    (a filter with a tail of unsettled tracks carries far more)."""
    from estimators import ConstantAcceleration, KalmanFilter
    from estimators.testing import random_sequence
    from recipes.r_test import nees_by_aspect

    seq = random_sequence(batch=400, steps=40, n_points=1, dtype=F64, seed=6, missed_probability=0.0)
    seq[keys.MEASUREMENT_SENSOR_POSE] = torch.full((400, 40, 1, 3), -200.0, dtype=F64)  # a sensor far from every track
    seq[keys.STEP_MASK] = torch.ones(400, 40, dtype=torch.bool)
    seq[keys.STEP_MASK][:, :10] = False  # past the start
    kf = KalmanFilter(ConstantAcceleration(0.5), initial_acceleration_std=1.0).double()
    result = nees_by_aspect(kf, [seq])
    assert 3.6 <= result["mean"] <= 4.4, result["mean"]
    assert 0.12 <= result["top_5_percent_share"] <= 0.18, result["top_5_percent_share"]
    assert sum(b.get("share", 0.0) for b in result["bins"]) == pytest.approx(1.0)
    for row in result["bins"]:
        if row["count"] > 500:
            assert 3.3 <= row["mean"] <= 4.7, row
