"""The IMM's turn rate from the training split: the yaw rate of the true motion, its quantiles,
and an IMM whose turn modes take the chosen one."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from estimators import IMM, ConstantVelocity, keys
from recipes.motion_fit import candidate_turn_rates, with_turn_rate, yaw_rates


def _turning(rates, speed=8.0, steps=30):
    """Tracks in coordinated turns at ``rates`` (rad/s), one track each, sampled every 0.1 s."""
    t = torch.arange(steps, dtype=torch.float64) * 0.1
    w = torch.tensor(rates, dtype=torch.float64)[:, None]
    heading = w * t
    vx, vy = speed * heading.cos(), speed * heading.sin()
    state = torch.stack([torch.zeros_like(vx), torch.zeros_like(vx), vx, vy, -w * vy, w * vx], -1)
    return TensorDict({keys.TARGET_STATE: state, keys.TARGET_MASK: torch.ones(*state.shape, dtype=torch.bool),
                       keys.STEP_MASK: torch.ones(state.shape[:2], dtype=torch.bool)}, batch_size=state.shape[:2])


def test_yaw_rate_is_that_of_the_true_turn():
    rates = yaw_rates([_turning([0.2, -0.5, 0.0])])
    expected = torch.tensor([0.2, 0.5, 0.0], dtype=torch.float64).repeat_interleave(30)
    torch.testing.assert_close(rates, expected, rtol=0, atol=1e-12)


def test_slow_and_unknown_steps_are_left_out():
    batch = _turning([0.3, 0.4])
    batch[keys.TARGET_STATE][1, :, 2:4] *= 0.1  # 0.8 m/s: no heading to speak of
    mask = batch[keys.STEP_MASK].clone()
    mask[0, :10] = False  # padded steps
    batch[keys.STEP_MASK] = mask
    rates = yaw_rates([batch])
    assert rates.numel() == 20 and torch.allclose(rates, torch.full((20,), 0.3, dtype=torch.float64))
    with pytest.raises(ValueError, match="no step with a known true velocity"):
        yaw_rates([batch[1:]])


def test_candidates_are_quantiles_and_the_turn_modes_take_the_choice():
    rates = [0.01 * i for i in range(101)]  # uniform 0..1 rad/s, a step each: quantile q is about q
    candidates = candidate_turn_rates([_turning(rates, steps=1)])
    assert candidates == [0.75, 0.9, 0.95, 0.99]
    imm = IMM()
    fitted = with_turn_rate(imm, 0.9)
    assert [getattr(m, "turn_rate", None) for m in fitted.models] == [None, None, 0.9, -0.9]
    assert [getattr(m, "turn_rate", None) for m in imm.models][2:] == [0.35, -0.35]  # the original is untouched
    with pytest.raises(ValueError, match="no ConstantTurn mode"):
        with_turn_rate(IMM(models=[ConstantVelocity(), ConstantVelocity()]), 0.5)
