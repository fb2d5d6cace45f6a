"""The innovation loss: maximum likelihood of a filter's noise from the measurements alone,
its masking, and its refusal of an estimator without a predictive density."""

from __future__ import annotations

import pytest
import torch

from estimators import ConstantAcceleration, KalmanFilter, KalmanNet, keys, rollout
from estimators.losses import InnovationLoss
from estimators.testing import random_sequence


def _loss(estimator, sequence):
    out = rollout(estimator, sequence, out_keys=InnovationLoss.estimate_keys)
    return InnovationLoss()(out.update(sequence.select(keys.IS_INIT)))


@pytest.mark.parametrize("start", [0.2, 3.0], ids=["from-below", "from-above"])
def test_minimising_it_recovers_the_process_noise_without_the_truth(start):
    """Data from a CA model with a 0.8 m/s² acceleration increment: gradient descent on the
    innovation loss alone (the truth is never read) brings the filter's noise std there
    (maximum likelihood: 0.817 from below and 0.836 from above on these 24 tracks; 0.797 from
    both on 64 tracks of 60 steps)."""
    sequence = random_sequence(batch=24, steps=40, n_points=2, dtype=torch.float64, seed=4, acceleration_increment_std=0.8)
    sequence = sequence.exclude("target")  # nothing to cheat with
    kf = KalmanFilter(ConstantAcceleration(noise_std=start, learnable=True)).double()
    optimiser = torch.optim.Adam(kf.parameters(), lr=0.1)
    for _ in range(80):
        loss = _loss(kf, sequence)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert float(kf.motion.noise_std.detach()) == pytest.approx(0.8, rel=0.1)


def test_starts_and_padding_count_for_nothing():
    sequence = random_sequence(batch=3, steps=8, n_points=2, dtype=torch.float64, seed=1)
    out = rollout(KalmanFilter().double(), sequence, out_keys=InnovationLoss.estimate_keys)
    out.update(sequence.select(keys.IS_INIT))
    step_mask = torch.ones(3, 8, dtype=torch.bool)
    step_mask[1, 5:] = False
    out.set(keys.STEP_MASK, step_mask)
    log_likelihood = out.get(keys.INNOVATION_LOG_LIKELIHOOD)
    counted = step_mask & ~sequence.get(keys.IS_INIT)[..., 0]
    expected = -log_likelihood.sum(-1)[counted].mean()
    torch.testing.assert_close(InnovationLoss()(out), expected, rtol=1e-12, atol=0)
    spoiled = log_likelihood.clone()
    spoiled[~counted] = 1e9  # what the start and the padding hold changes nothing
    torch.testing.assert_close(InnovationLoss()(out.set(keys.INNOVATION_LOG_LIKELIHOOD, spoiled)), expected, rtol=1e-12, atol=0)


def test_an_estimator_without_a_predictive_density_is_named():
    from estimators.baseline import MeasurementBaseline

    with pytest.raises(ValueError, match="InnovationLoss: KalmanNet has no predictive density"):
        InnovationLoss.check_estimator(KalmanNet())
    with pytest.raises(ValueError, match="InnovationLoss: MeasurementBaseline has no predictive density"):
        InnovationLoss.check_estimator(MeasurementBaseline())
    InnovationLoss.check_estimator(KalmanFilter())  # a filter with one trains
    with pytest.raises(ValueError, match="innovation.*missing"):
        InnovationLoss()(random_sequence(batch=2, steps=4))


def test_the_imms_transitions_and_turn_rates_learn_from_it():
    from estimators import IMM, ConstantTurn, ConstantVelocity

    imm = IMM(models=[ConstantVelocity(0.5), ConstantTurn(0.3, learnable_turn_rate=True)], learnable_transition=True).double()
    _loss(imm, random_sequence(batch=8, steps=20, n_points=2, dtype=torch.float64, seed=2)).backward()
    for name, parameter in (("transition_logits", imm.transition_logits), ("omega", imm.models[1].omega)):
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all() and parameter.grad.abs().sum() > 0, name
