"""The paper's distance-weighted position MSE, its masks, and the full-state variant."""

from __future__ import annotations

import math

import pytest
import torch

from estimators import KalmanFilter, keys, rollout
from estimators.losses import (
    DistanceWeightedLoss,
    distance_weight,
    distance_weighted_mse,
    distance_weighted_position_mse,
    distance_weighted_state_mse,
)
from estimators.testing import random_sequence


def test_weight_is_one_near_point_four_far_linear_between():
    r = torch.tensor([0.0, 20.0, 45.0, 70.0, 120.0, 500.0])
    torch.testing.assert_close(distance_weight(r), torch.tensor([1.0, 1.0, 0.85, 0.7, 0.4, 0.4]))
    # All four numbers are configurable.
    torch.testing.assert_close(distance_weight(r, 10.0, 60.0, 2.0, 1.0), torch.tensor([2.0, 1.8, 1.3, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="far_range"):
        distance_weight(r, 50.0, 50.0)


def test_position_mse_is_the_papers_formula():
    g = torch.Generator().manual_seed(0)
    estimate, target = torch.randn(3, 7, 6, generator=g), torch.randn(3, 7, 6, generator=g)
    ranges = 150 * torch.rand(3, 7, generator=g)
    w = distance_weight(ranges)
    expected = (w * (target[..., :2] - estimate[..., :2]).square().sum(-1)).mean()  # (1/K) Σ w ‖p − p̂‖², batch mean
    torch.testing.assert_close(distance_weighted_position_mse(estimate, target, ranges), expected)
    # Velocity and acceleration do not enter the position loss.
    other = estimate.clone()
    other[..., 2:] += 100.0
    torch.testing.assert_close(distance_weighted_position_mse(other, target, ranges), expected)


def test_padded_steps_and_unknown_components_count_for_nothing():
    g = torch.Generator().manual_seed(1)
    estimate, target = torch.randn(2, 5, 6, generator=g), torch.randn(2, 5, 6, generator=g)
    ranges = torch.full((2, 5), 10.0)
    step_mask = torch.tensor([[True, True, True, False, False], [True, True, True, True, True]])
    padded_target = target.clone()
    padded_target[~step_mask] = math.nan  # padding may hold anything
    loss = distance_weighted_position_mse(estimate, padded_target, ranges, step_mask=step_mask)
    per_step = (target - estimate)[..., :2].square().sum(-1)
    torch.testing.assert_close(loss, per_step[step_mask].mean())
    # Unknown y at one step: only x counts there; a step with neither is not counted.
    target_mask = torch.ones(2, 5, 6, dtype=torch.bool)
    target_mask[0, 1, 1] = False
    target_mask[1, 2, :2] = False
    loss = distance_weighted_position_mse(estimate, target, ranges, target_mask=target_mask)
    manual = per_step.clone()
    manual[0, 1] = (target - estimate)[0, 1, 0].square()
    counted = torch.ones(2, 5, dtype=torch.bool)
    counted[1, 2] = False
    torch.testing.assert_close(loss, manual[counted].mean())
    # Gradients are finite even with NaN in the padding.
    estimate.requires_grad_(True)
    distance_weighted_position_mse(estimate, padded_target, ranges, step_mask=step_mask).backward()
    assert torch.isfinite(estimate.grad).all() and (estimate.grad[~step_mask] == 0).all()


def test_nothing_counted_gives_zero_not_nan():
    estimate = torch.zeros(1, 3, 6, requires_grad=True)
    loss = distance_weighted_position_mse(estimate, torch.ones(1, 3, 6), torch.zeros(1, 3), step_mask=torch.zeros(1, 3, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()


def test_full_state_variant_and_reductions():
    g = torch.Generator().manual_seed(2)
    estimate, target = torch.randn(4, 6, 6, generator=g), torch.randn(4, 6, 6, generator=g)
    ranges = 100 * torch.rand(4, 6, generator=g)
    lam = torch.tensor([1.0, 1.0, 0.5, 0.5, 0.1, 0.1])
    expected = (distance_weight(ranges) * ((target - estimate).square() * lam).sum(-1)).mean()
    torch.testing.assert_close(distance_weighted_state_mse(estimate, target, ranges, component_weights=lam), expected)
    per_step = distance_weighted_mse(estimate, target, ranges, reduction="none")
    assert per_step.shape == (4, 6)
    torch.testing.assert_close(distance_weighted_mse(estimate, target, ranges, reduction="sum"), per_step.sum())
    with pytest.raises(ValueError, match="component_weights"):
        distance_weighted_state_mse(estimate, target, ranges, component_weights=[1.0, 2.0])


def test_tensordict_loss_reads_the_schema_and_names_missing_keys():
    seq = random_sequence(batch=3, steps=8)
    out = rollout(KalmanFilter(), seq).update(seq.select("target"))
    expected = distance_weighted_position_mse(out[keys.POSTERIOR_STATE], seq[keys.TARGET_STATE], seq[keys.TARGET_RANGE])
    torch.testing.assert_close(DistanceWeightedLoss()(out), expected)
    full = DistanceWeightedLoss(full_state=True, component_weights=[1, 1, 0, 0, 0, 0])
    torch.testing.assert_close(full(out), expected)
    with pytest.raises(ValueError, match="'target', 'range'"):
        DistanceWeightedLoss()(out.exclude(keys.TARGET_RANGE))
    with pytest.raises(ValueError, match="'target', 'mask'"):
        distance_weighted_position_mse(out[keys.POSTERIOR_STATE], seq[keys.TARGET_STATE], seq[keys.TARGET_RANGE], target_mask=torch.ones(3, 8, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="'target', 'range'"):
        distance_weighted_position_mse(out[keys.POSTERIOR_STATE], seq[keys.TARGET_STATE], seq[keys.TARGET_RANGE][:, :4])
