"""Motion models against closed forms and an independent library (filterpy's Q)."""

import math

import numpy as np
import pytest
import torch
from filterpy.common import Q_discrete_white_noise

from estimators import ConstantAcceleration, ConstantTurn, ConstantVelocity


def _per_axis(F, axis):
    return F[..., axis::2, axis::2]


def test_constant_acceleration_matches_kinematics_and_filterpy_q():
    model = ConstantAcceleration(noise_std=0.7).double()
    dt = torch.tensor([0.05, 0.3], dtype=torch.float64)
    F, Q = model(dt)
    for i, h in enumerate(dt.tolist()):
        expected = np.array([[1, h, h * h / 2], [0, 1, h], [0, 0, 1]])
        q = Q_discrete_white_noise(dim=3, dt=h, var=0.49)
        for axis in (0, 1):
            np.testing.assert_allclose(_per_axis(F[i], axis).numpy(), expected, atol=1e-15)
            np.testing.assert_allclose(_per_axis(Q[i], axis).numpy(), q, atol=1e-15)
        # The axes do not couple.
        assert torch.count_nonzero(F[i][0::2, 1::2]) == 0 and torch.count_nonzero(Q[i][0::2, 1::2]) == 0


def test_constant_velocity_zeroes_the_mean_acceleration():
    F, Q = ConstantVelocity(noise_std=2.0).double()(torch.tensor(0.2, dtype=torch.float64))
    x = torch.tensor([1.0, 2.0, 3.0, -1.0, 5.0, 7.0], dtype=torch.float64)
    torch.testing.assert_close(F @ x, torch.tensor([1.6, 1.8, 3.0, -1.0, 0.0, 0.0], dtype=torch.float64))
    # DWNA: Q = σ² Γ Γᵀ with Γ = (dt²/2, dt, 1) per axis.
    gamma = torch.tensor([0.02, 0.2, 1.0], dtype=torch.float64)
    torch.testing.assert_close(Q[0::2, 0::2], 4.0 * torch.outer(gamma, gamma))


@pytest.mark.parametrize("turn_rate", [0.4, -0.9])
def test_constant_turn_follows_a_circle(turn_rate):
    """Starting on a circle, many small CT steps land exactly on the analytic trajectory."""
    speed, dt, steps = 8.0, 0.05, 40
    model = ConstantTurn(turn_rate=turn_rate).double()
    F = model.transition(torch.tensor(dt, dtype=torch.float64))
    x = torch.tensor([0.0, 0.0, speed, 0.0, 0.0, turn_rate * speed], dtype=torch.float64)
    for _ in range(steps):
        x = F @ x
    t = dt * steps
    w = turn_rate
    expected = torch.tensor(
        [speed * math.sin(w * t) / w, speed * (1 - math.cos(w * t)) / w, speed * math.cos(w * t), speed * math.sin(w * t),
         -w * speed * math.sin(w * t), w * speed * math.cos(w * t)], dtype=torch.float64)
    torch.testing.assert_close(x, expected, rtol=0, atol=1e-12)


def test_constant_turn_with_zero_rate_is_constant_velocity():
    dt = torch.tensor([0.1, 0.7], dtype=torch.float64)
    ct, cv = ConstantTurn(turn_rate=0.0).double(), ConstantVelocity().double()
    torch.testing.assert_close(ct.transition(dt), cv.transition(dt))
    tiny = ConstantTurn(turn_rate=1e-9).double().transition(dt)
    torch.testing.assert_close(tiny, cv.transition(dt), rtol=0, atol=1e-8)


def test_noise_std_is_positive_and_learnable_only_when_asked():
    frozen, learnable = ConstantAcceleration(0.3), ConstantAcceleration(0.3, learnable=True)
    assert not frozen.log_noise_std.requires_grad and learnable.log_noise_std.requires_grad
    with torch.no_grad():
        learnable.log_noise_std.fill_(-50.0)
    assert learnable.noise_std > 0
    with pytest.raises(ValueError, match="noise_std"):
        ConstantVelocity(noise_std=0.0)


def test_batched_dt_of_any_shape():
    dt = torch.rand(3, 5, 2) + 0.01
    for model in (ConstantVelocity(), ConstantAcceleration(), ConstantTurn(0.3)):
        F, Q = model(dt)
        assert F.shape == Q.shape == (3, 5, 2, 6, 6)
        torch.testing.assert_close(F[1, 2, 1], model.transition(dt[1, 2, 1]))
