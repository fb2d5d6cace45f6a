"""Gradients reach every learnable parameter, and are right (gradcheck, float64)."""

import pytest
import torch

from estimators import IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, keys, rollout
from estimators.testing import random_sequence


def _two_steps(seed):
    return random_sequence(batch=2, steps=3, n_points=2, dtype=torch.float64, seed=seed)


def _loss(estimator, seq):
    out = rollout(estimator, seq)
    # The likelihood term reaches the noise through S; the state term through the gain.
    return out[keys.POSTERIOR_STATE].square().sum() + out[keys.INNOVATION_LOG_LIKELIHOOD].sum()


def _bind(module, name, tensor):
    """Replace parameter ``name`` by ``tensor``, so gradcheck can perturb it as an input."""
    delattr(module, name)
    setattr(module, name, tensor)


def test_kalman_filter_gradcheck_wrt_noise():
    seq = _two_steps(0)

    def loss_of(log_std):
        kf = KalmanFilter(motion=ConstantAcceleration()).double()
        _bind(kf.motion, "log_noise_std", log_std)
        return _loss(kf, seq)

    log_std = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(loss_of, (log_std,))


def test_imm_gradcheck_wrt_noise_and_transition():
    seq = _two_steps(1)

    def loss_of(log_stds, logits):
        imm = IMM(models=[ConstantVelocity(), ConstantAcceleration(), ConstantTurn(0.4)]).double()
        for model, log_std in zip(imm.models, log_stds.unbind()):
            _bind(model, "log_noise_std", log_std)
        _bind(imm, "transition_logits", logits)
        return _loss(imm, seq)

    log_stds = torch.tensor([-0.5, 0.2, -0.1], dtype=torch.float64, requires_grad=True)
    logits = (torch.eye(3, dtype=torch.float64) * 3).requires_grad_(True)
    assert torch.autograd.gradcheck(loss_of, (log_stds, logits))


@pytest.mark.parametrize("native", [False, True], ids=["torch", "operator"])
def test_imm_gradcheck_wrt_turn_rates_and_dt(native):
    """A learnable turn rate's gradient and dt's (both through F, dt's through Q too), on the
    torch recursion and on the recursion operator's adjoint (the path training takes on the CPU)."""
    from estimators.ops import library

    if native and (library.compiler() is None or not library.available()):
        pytest.skip("no C++ compiler here")
    seq = _two_steps(2)

    def loss_of(omegas, dt):
        imm = IMM(models=[ConstantVelocity(), ConstantTurn(0.4), ConstantTurn(-0.3)], native=native).double()
        for model, omega in zip(imm.models[1:], omegas.unbind()):
            _bind(model, "omega", omega)
        return _loss(imm, seq.clone().set(keys.DT, dt))

    omegas = torch.tensor([0.4, -0.3], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(loss_of, (omegas, seq[keys.DT].clone().requires_grad_()))


@pytest.mark.parametrize("make", [
    lambda: KalmanFilter(motion=ConstantAcceleration(0.5, learnable=True)),
    lambda: IMM(models=[ConstantVelocity(0.5, learnable=True), ConstantTurn(0.3, 0.5, learnable=True, learnable_turn_rate=True)],
                learnable_transition=True),
], ids=["KalmanFilter", "IMM"])
def test_every_learnable_parameter_gets_a_gradient(make):
    estimator = make()
    _loss(estimator, random_sequence(batch=3, steps=6, n_points=2, seed=3)).backward()
    learnable = [(n, p) for n, p in estimator.named_parameters() if p.requires_grad]
    assert learnable
    for name, p in learnable:
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
