"""The IMM's recursion operator (``kalmanbench::imm_recursion``, a Kalman filter as its one-mode
case) equals the torch recursion of :mod:`estimators.dense` on every output and on the
gradient of every input, passes opcheck and checks its arguments."""

from __future__ import annotations

import pytest
import torch

from estimators import IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, dense, keys, rollout
from estimators.ops import library
from estimators.ops import recursion as ops_recursion
from estimators.equations import Unfactorable, fused_measurement
from estimators.equations import initial_estimate
from estimators.testing import random_sequence

pytestmark = pytest.mark.skipif(library.compiler() is None or not library.available(), reason="no C++ compiler here")
f64 = torch.float64


def _models(r: int):
    return [ConstantVelocity(0.5), ConstantAcceleration(0.7), ConstantTurn(0.35, 0.6), ConstantTurn(-0.35, 0.4)][:r]


def _recursion_inputs(r: int, carried: bool, n=4, steps=20, seed=3):
    """The recursion's inputs from a random sequence: a track restarting mid-sequence, steps
    without points; the transition matrix, start probabilities, R (via a factor), the noise
    and the carried state as leaves that want gradients."""
    g = torch.Generator().manual_seed(seed)
    seq = random_sequence(batch=n, steps=steps, n_points=3, dtype=f64, seed=seed)
    z, R, mask, dt = (seq[k] for k in (keys.MEASUREMENT_Z, keys.MEASUREMENT_R, keys.MEASUREMENT_MASK, keys.DT))
    is_init = seq[keys.IS_INIT][..., 0].clone()
    is_init[1, steps // 2] = True
    if carried:
        is_init[:, 0] = False
    leaves = {
        "logits": torch.randn(r, r, generator=g, dtype=f64) + 3 * torch.eye(r, dtype=f64),
        "initial": torch.randn(r, generator=g, dtype=f64),
        "z": z.clone(),
        "R_factor": torch.linalg.cholesky(R),
        "log_std": torch.linspace(-0.5, 0.3, r, dtype=f64),
        "F_offset": 0.01 * torch.randn(r, 6, 6, generator=g, dtype=f64),  # F's gradient (a learnable turn rate's path)
    }
    if carried:
        leaves.update(carry_logits=torch.randn(n, r, generator=g, dtype=f64), carry_state=torch.randn(n, r, 6, generator=g, dtype=f64),
                      carry_factor=torch.randn(n, r, 6, 6, generator=g, dtype=f64))
    return {k: v.requires_grad_() for k, v in leaves.items()}, mask, dt, is_init


def _arguments(r: int, leaves: dict, mask, dt, is_init) -> tuple:
    """The recursion's arguments (as :func:`estimators.dense._run_recursion` makes them)."""
    R = leaves["R_factor"] @ leaves["R_factor"].mT + 0.05 * torch.eye(4, dtype=f64)  # symmetric: the gradient's meaning
    init_state, init_cov, used = initial_estimate(leaves["z"], R, mask, 4.0)
    updates = mask & ~(used & is_init[..., None])
    fused_z, fused_R, valid = fused_measurement(leaves["z"], R, updates)
    safe_dt = torch.where(is_init, torch.ones_like(dt), dt)
    models = _models(r)
    F = torch.stack([m.transition(safe_dt) for m in models], 2) + leaves["F_offset"]
    Q = torch.stack([m.process_noise(safe_dt) / m.noise_std.double() ** 2 for m in models], 2) * (2 * leaves["log_std"]).exp()[:, None, None]
    carry = None
    if "carry_state" in leaves:
        factor = leaves["carry_factor"]
        carry = (torch.softmax(leaves["carry_logits"], -1), leaves["carry_state"], factor @ factor.mT + torch.eye(6, dtype=f64))
    return (torch.softmax(leaves["logits"], -1), torch.softmax(leaves["initial"], -1), fused_z, fused_R, valid, is_init,
            init_state, init_cov, F, Q, carry)


def _recursion(native_path: bool, r: int, leaves: dict, mask, dt, is_init) -> dict:
    run = ops_recursion.recursion if native_path else dense.recursion
    return run(*_arguments(r, leaves, mask, dt, is_init))


@pytest.mark.parametrize("r, carried", [(4, False), (3, True), (1, False), (1, True)],
                         ids=["IMM-4", "IMM-3-carried", "KF", "KF-carried"])
def test_operator_equals_the_torch_recursion_on_outputs_and_every_gradient(r, carried):
    leaves, mask, dt, is_init = _recursion_inputs(r, carried)
    outputs = [_recursion(path, r, leaves, mask, dt, is_init) for path in (False, True)]
    weights = {k: torch.randn(v.shape, generator=torch.Generator().manual_seed(i), dtype=f64)
               for i, (k, v) in enumerate(outputs[0].items())}
    gradients = []
    for out in outputs:
        loss = sum((weights[k] * v).sum() for k, v in out.items())
        grads = torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)
        # Unused: the torch recursion skips a single mode's mixing and probabilities (exactly 1).
        gradients.append({k: torch.zeros_like(v) if g is None else g for (k, v), g in zip(leaves.items(), grads)})
    for key in outputs[0]:
        torch.testing.assert_close(outputs[1][key], outputs[0][key], rtol=1e-10, atol=1e-10, msg=key)
    for key in leaves:
        expected = gradients[0][key]
        if r > 1 or key not in ("logits", "initial", "carry_logits"):  # a KF's one mode: probabilities 1 whatever the logits
            assert expected.abs().max() > 0, key
        torch.testing.assert_close(gradients[1][key], expected, rtol=1e-9, atol=1e-10, msg=key)


def test_operator_gradcheck_through_the_imm_and_the_kf():
    seq = random_sequence(batch=2, steps=5, n_points=2, dtype=f64, seed=7)
    inputs = [seq[k] for k in (keys.MEASUREMENT_Z, keys.MEASUREMENT_R, keys.MEASUREMENT_MASK, keys.DT)]
    is_init = seq[keys.IS_INIT][..., 0]

    def with_noise(models, log_std):
        for model, value in zip(models, log_std):
            del model.log_noise_std
            model.log_noise_std = value
        return models

    def imm_loss(log_std, logits):
        out = dense.run_imm(with_noise(_models(3), log_std), torch.softmax(logits, -1), torch.full((3,), 1 / 3, dtype=f64),
                            *inputs, is_init, 4.0, native=True)
        return out[keys.POSTERIOR_STATE].square().sum() + out[keys.INNOVATION_LOG_LIKELIHOOD].sum()

    def kf_loss(log_std):
        out = dense.run_kf(with_noise(_models(2)[1:], log_std)[0], *inputs, is_init, 4.0)
        return out[keys.POSTERIOR_STATE].square().sum() + out[keys.PRIOR_COVARIANCE].diagonal(dim1=-2, dim2=-1).sum()

    log_std = torch.tensor([0.1, -0.3, 0.2], dtype=f64, requires_grad=True)
    logits = (torch.eye(3, dtype=f64) * 2).requires_grad_()
    assert torch.autograd.gradcheck(imm_loss, (log_std, logits))
    assert torch.autograd.gradcheck(kf_loss, (log_std[:1].detach().clone().requires_grad_(),))


@pytest.mark.parametrize("carried", [False, True], ids=["fresh", "carried"])
def test_recursion_operator_passes_opcheck(carried):
    leaves, mask, dt, is_init = _recursion_inputs(3, carried, n=3, steps=6)
    *inputs, carry = _arguments(3, leaves, mask, dt, is_init)
    args = [t.detach().contiguous() for t in (*inputs, *(carry or ()))]
    differentiable = [k not in (4, 5) for k in range(len(args))]  # not valid, is_init
    args = [t.requires_grad_() if wants else t for t, wants in zip(args, differentiable)]
    torch.library.opcheck(torch.ops.kalmanbench.imm_recursion, args if carried else [*args, None, None, None])


def test_operator_checks_its_arguments_and_reports_unfactorable_updates():
    leaves, mask, dt, is_init = _recursion_inputs(2, False, n=2, steps=4)
    with torch.no_grad():
        out = _recursion(True, 2, leaves, mask, dt, is_init)
    n, steps = mask.shape[:2]
    good = dict(transition=torch.eye(2, dtype=f64), initial=torch.full((2,), 0.5, dtype=f64), z=torch.zeros(n, steps, 4, dtype=f64),
                R=torch.eye(4, dtype=f64).expand(n, steps, 4, 4).contiguous(), valid=torch.ones(n, steps, dtype=torch.bool),
                is_init=torch.zeros(n, steps, dtype=torch.bool), state=torch.zeros(n, steps, 6, dtype=f64),
                cov=torch.eye(6, dtype=f64).expand(n, steps, 6, 6).contiguous(),
                F=torch.eye(6, dtype=f64).expand(n, steps, 2, 6, 6).contiguous(), Q=torch.zeros(n, steps, 2, 6, 6, dtype=f64))
    assert out["probs"].shape == (n, steps, 2)
    op = torch.ops.kalmanbench.imm_recursion
    bad_shape = {**good, "Q": good["Q"][:, :, :1].contiguous()}
    with pytest.raises(RuntimeError, match=r"imm_recursion: Q must have shape \[2, 4, 2, 6, 6\]"):
        op(*bad_shape.values(), None, None, None)
    with pytest.raises(RuntimeError, match="imm_recursion: z must be Double"):
        op(*{**good, "z": good["z"].float()}.values(), None, None, None)
    with pytest.raises(RuntimeError, match="carried state comes whole"):
        op(*good.values(), torch.full((n, 2), 0.5, dtype=f64), None, None)
    negative = {**good, "R": -10 * good["R"]}  # S = P + R not positive definite
    with pytest.raises(Unfactorable):
        ops_recursion.recursion(*negative.values())


def _imm(native_flag=True) -> IMM:
    models = [ConstantVelocity(0.5, learnable=True), ConstantAcceleration(0.7, learnable=True)]
    return IMM(models=models, learnable_transition=True, native=native_flag).double()


@pytest.mark.parametrize("make", [lambda native_flag: _imm(native_flag),
                                  lambda native_flag: KalmanFilter(ConstantAcceleration(0.6, learnable=True), native=native_flag).double()],
                         ids=["IMM", "KF"])
def test_training_on_the_cpu_takes_the_operator_and_native_false_the_torch_path(make, monkeypatch):
    seq = random_sequence(batch=3, steps=8, n_points=2, dtype=f64, seed=9)
    calls = []
    real = ops_recursion.recursion
    monkeypatch.setattr(ops_recursion, "recursion", lambda *a: calls.append(1) or real(*a))
    on_operator = rollout(make(True), seq, out_keys=[keys.POSTERIOR_STATE])
    assert calls
    calls.clear()
    on_torch = rollout(make(False), seq, out_keys=[keys.POSTERIOR_STATE])
    assert not calls
    torch.testing.assert_close(on_operator[keys.POSTERIOR_STATE], on_torch[keys.POSTERIOR_STATE], rtol=1e-10, atol=1e-10)


def test_more_models_than_the_operator_holds_take_the_torch_recursion_in_float64_with_a_carry():
    # The operator declines nine models; the torch recursion then runs in the operator's
    # float64, the carried float32 state widened with the inputs.
    seq = random_sequence(batch=3, steps=8, n_points=2, seed=4)
    make = lambda: IMM(models=[ConstantVelocity(0.3 + 0.1 * k, learnable=True) for k in range(9)])  # noqa: E731
    reference = make()
    reference.differentiable_sequence = lambda *args: None  # the step-by-step reference
    whole = rollout(reference, seq)
    imm = make()
    first = rollout(imm, seq[:, :4])
    second = rollout(imm, seq[:, 4:], state=first[:, -1])
    torch.testing.assert_close(second[keys.POSTERIOR_STATE], whole[keys.POSTERIOR_STATE][:, 4:], rtol=1e-4, atol=1e-4)
