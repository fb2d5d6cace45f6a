"""The IMM's turn rate from the traffic it will track: candidates from the training split's
yaw rates, the choice made on the validation split.

A coordinated-turn mode helps where its turn rate is near the target's; the default
(0.35 rad/s) is a guess about urban junctions. Here the candidates are quantiles of the
training split's true yaw rates ``ω = (vx ay − vy ax) / |v|²`` over the steps of moving
targets (where the heading is defined), and the IMM's two turn modes take the candidate with
the lowest position RMSE on the validation split. No report split (test, the drives) is
looked at, so a drive whose turns the traffic does not contain (the figure eight's ~0.5-1
rad/s) is a genuine test of the choice.

Example:
    >>> import torch
    >>> from estimators import keys
    >>> from estimators.testing import random_sequence
    >>> seq = random_sequence(batch=8, steps=20)
    >>> rates = yaw_rates([seq])
    >>> bool((rates >= 0).all()), len(candidate_turn_rates([seq]))
    (True, 4)
"""

from __future__ import annotations

import copy
from collections.abc import Iterable

import torch
from tensordict import TensorDictBase

from estimators import IMM, keys
from estimators.motion import ConstantTurn
from recipes.noise_fit import known_truth

QUANTILES = (0.75, 0.9, 0.95, 0.99)
MIN_SPEED = 2.0  # m/s: below it the heading, and so the yaw rate, is not defined by the motion


def yaw_rates(batches: Iterable[TensorDictBase], min_speed: float = MIN_SPEED) -> torch.Tensor:
    """``|ω|`` (rad/s) at every real step whose true velocity and acceleration are known and
    whose speed is at least ``min_speed``."""
    values = []
    for batch in batches:
        truth = batch.get(keys.TARGET_STATE).double()
        known = known_truth(batch, 6)
        vx, vy, ax, ay = truth[..., 2], truth[..., 3], truth[..., 4], truth[..., 5]
        speed_squared = vx * vx + vy * vy
        moving = known & (speed_squared >= min_speed**2)
        values.append(((vx * ay - vy * ax) / speed_squared.clamp_min(min_speed**2))[moving].abs())
    rates = torch.cat(values) if values else torch.empty(0, dtype=torch.float64)
    if rates.numel() == 0:
        raise ValueError(f"yaw_rates: no step with a known true velocity and acceleration and a speed >= {min_speed} m/s "
                         "(the turn rate is fitted on simulated ground truth)")
    return rates


def candidate_turn_rates(batches: Iterable[TensorDictBase], quantiles: Iterable[float] = QUANTILES) -> list[float]:
    """The :data:`QUANTILES` of the training split's ``|ω|``, rounded to 0.01 rad/s."""
    rates = yaw_rates(batches)
    return [round(float(torch.quantile(rates, q)), 2) for q in quantiles]


def learned_turn_rates(imm: IMM) -> list[float]:
    """The turn rates (rad/s) of ``imm``'s coordinated-turn modes, in mode order."""
    return [model.turn_rate for model in imm.models if isinstance(model, ConstantTurn)]


def with_turn_rate(imm: IMM, turn_rate: float) -> IMM:
    """A copy of ``imm`` whose coordinated-turn modes turn at ``±turn_rate`` (each keeps its sign)."""
    if not any(isinstance(m, ConstantTurn) for m in imm.models):
        raise ValueError(f"with_turn_rate: {type(imm).__name__} has no ConstantTurn mode to fit")
    fitted = copy.deepcopy(imm)
    for model in fitted.models:
        if isinstance(model, ConstantTurn):
            model.turn_rate = turn_rate if model.turn_rate >= 0 else -turn_rate
    return fitted
