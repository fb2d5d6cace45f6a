"""The whole-sequence forms equal the reference step on every output and gradient: on the CPU
the recursion operator (:mod:`estimators.ops.recursion`, the KF as one mode), elsewhere (and
with ``native=False``) the torch recursion of :mod:`estimators.dense` (the KF as one mode too)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from estimators import IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, OracleFilter, dense, keys, rollout
from estimators.testing import assert_as_accurate_as, random_sequence


def _imm(native: bool = True) -> IMM:
    models = [ConstantVelocity(0.5, learnable=True), ConstantAcceleration(0.7, learnable=True),
              ConstantTurn(0.35, 0.4, learnable=True)]
    return IMM(models=models, learnable_transition=True, native=native).double()


def _kf(native: bool = True) -> KalmanFilter:
    return KalmanFilter(ConstantAcceleration(0.6, learnable=True), initial_acceleration_std=2.0, native=native).double()


# Each fast path: the operator (where built) and the torch ones (CUDA, no compiler, native=False).
FAST_PATHS = [pytest.param(_kf, id="KF-operator"), pytest.param(lambda: _kf(native=False), id="KF-torch"),
              pytest.param(_imm, id="IMM-operator"), pytest.param(lambda: _imm(native=False), id="IMM-torch")]


def _reference(estimator):
    """The same estimator made to take the step-by-step reference path."""
    estimator.differentiable_sequence = lambda *args: None
    return estimator


def _loss(out):
    return (out[keys.POSTERIOR_STATE].square().sum() + out[keys.INNOVATION_LOG_LIKELIHOOD].sum()
            + out[keys.PRIOR_COVARIANCE].diagonal(dim1=-2, dim2=-1).log().sum())


@pytest.mark.parametrize("make", FAST_PATHS)
def test_dense_path_equals_the_reference_step(make):
    # 2-D batch, three points with masked ones, missed steps and mid-sequence resets.
    seq = random_sequence(batch=6, steps=14, n_points=3, dtype=torch.float64, seed=3).reshape(2, 3, 14)
    is_init = seq[keys.IS_INIT].clone()
    is_init[0, 1, 7] = True
    seq[keys.IS_INIT] = is_init
    fast, reference = make(), _reference(make())
    outputs = [rollout(model, seq) for model in (fast, reference)]
    assert set(outputs[0].keys(True, True)) == set(outputs[1].keys(True, True))
    for key in outputs[1].keys(True, True):
        torch.testing.assert_close(outputs[0][key], outputs[1][key], rtol=1e-10, atol=1e-10, msg=str(key))
    gradients = [torch.autograd.grad(_loss(out), [p for p in model.parameters() if p.requires_grad])
                 for out, model in zip(outputs, (fast, reference))]
    for fast_grad, reference_grad in zip(*gradients):
        torch.testing.assert_close(fast_grad, reference_grad, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("make", FAST_PATHS)
@pytest.mark.parametrize("steps", [1, 2, 3, 8, 13])
def test_fast_path_with_only_the_posterior_state_wanted(make, steps):
    # What a state loss asks for: the IMM fuses each step's points, the KF skips the priors and
    # innovations; sequences of one step and longer.
    seq = random_sequence(batch=5, steps=steps, n_points=4, dtype=torch.float64, seed=steps)
    if steps > 2:
        is_init = seq[keys.IS_INIT].clone()
        is_init[1, steps // 2] = True
        seq[keys.IS_INIT] = is_init
    fast, reference = make(), _reference(make())
    wanted = [keys.POSTERIOR_STATE]
    outputs = [rollout(model, seq, out_keys=wanted) for model in (fast, reference)]
    assert list(outputs[0].keys(True, True)) == wanted
    torch.testing.assert_close(outputs[0][keys.POSTERIOR_STATE], outputs[1][keys.POSTERIOR_STATE], rtol=1e-10, atol=1e-10)
    if steps == 1:
        return  # a track's first step depends on no parameter
    gradients = [torch.autograd.grad(out[keys.POSTERIOR_STATE].square().sum(), [p for p in m.parameters() if p.requires_grad])
                 for out, m in zip(outputs, (fast, reference))]
    for fast_grad, reference_grad in zip(*gradients):
        torch.testing.assert_close(fast_grad, reference_grad, rtol=1e-8, atol=1e-10)


def test_kf_recursion_equals_the_sequential_filter_in_float32():
    # Training runs in float32: the fused points and the cheaper update stay as accurate as the step.
    seq = random_sequence(batch=16, steps=100, n_points=4, dtype=torch.float32, seed=21)
    fast, reference = _kf(native=False).float(), _reference(_kf().float())
    outputs = [rollout(model, seq) for model in (fast, reference)]
    truth = rollout(_reference(_kf().double()), seq.apply(lambda t: t.double() if t.is_floating_point() else t))
    for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.INNOVATION_LOG_LIKELIHOOD):
        assert_as_accurate_as(outputs[0][key], outputs[1][key], truth[key], str(key))


def _oracle() -> OracleFilter:
    return OracleFilter().double()


@torch.no_grad()
def test_oracle_sequence_on_the_recursion_equals_its_steps():
    # The true acceleration as a known input of the torch recursion; no kernel serves the oracle.
    seq = random_sequence(batch=5, steps=12, n_points=3, dtype=torch.float64, seed=4)
    is_init = seq[keys.IS_INIT].clone()
    is_init[2, 6] = True
    seq[keys.IS_INIT] = is_init
    whole = rollout(_reference(_oracle()), seq)
    outputs = rollout(_oracle(), seq)
    for key in whole.keys(True, True):
        torch.testing.assert_close(outputs[key], whole[key], rtol=1e-10, atol=1e-10, msg=str(key))


def test_kf_recursion_gradcheck_wrt_noise():
    seq = random_sequence(batch=2, steps=7, n_points=2, dtype=torch.float64, seed=8)
    kf = _kf()
    inputs = [seq[k] for k in (keys.MEASUREMENT_Z, keys.MEASUREMENT_R, keys.MEASUREMENT_MASK, keys.DT)]

    def loss_of(log_std):
        model = ConstantAcceleration(noise_std=1.0)
        del model.log_noise_std
        model.log_noise_std = log_std
        return _loss(dense.run_kf(model, *inputs, seq[keys.IS_INIT][..., 0], kf.initial_acceleration_std**2))

    assert torch.autograd.gradcheck(loss_of, (torch.tensor(-0.2, dtype=torch.float64, requires_grad=True),))


@pytest.mark.parametrize("make", [*FAST_PATHS, pytest.param(_oracle, id="oracle")])
def test_dense_path_continues_from_carried_state(make):
    seq = random_sequence(batch=4, steps=12, n_points=2, dtype=torch.float64, seed=5)
    fast, reference = make(), _reference(make())
    whole = rollout(reference, seq)
    first = rollout(fast, seq[:, :5])
    second = rollout(fast, seq[:, 5:], state=first[:, -1])
    torch.testing.assert_close(torch.cat([first, second], 1)[keys.POSTERIOR_STATE], whole[keys.POSTERIOR_STATE])


def test_dense_imm_gradcheck_wrt_noise_and_transition_logits():
    seq = random_sequence(batch=2, steps=4, n_points=2, dtype=torch.float64, seed=7)
    imm = _imm()
    inputs = [seq[k] for k in (keys.MEASUREMENT_Z, keys.MEASUREMENT_R, keys.MEASUREMENT_MASK, keys.DT)]

    def loss_of(log_std, logits):
        # Fresh models whose noise is the perturbed input (gradcheck needs plain tensors).
        models = [type(m)(*((m.turn_rate,) if isinstance(m, ConstantTurn) else ()), noise_std=1.0) for m in imm.models]
        for model, value in zip(models, log_std):
            del model.log_noise_std
            model.log_noise_std = value
        out = dense.run_imm(models, torch.softmax(logits, -1), imm.initial_probabilities, *inputs,
                            seq[keys.IS_INIT][..., 0], imm.initial_acceleration_std**2)
        return _loss(out)

    log_std = torch.tensor([0.1, -0.3, 0.2], dtype=torch.float64, requires_grad=True)
    logits = imm.transition_logits.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(loss_of, (log_std, logits))


@pytest.mark.parametrize("make", [lambda: _kf(native=False), lambda: _imm(native=False)], ids=["KF", "IMM"])
def test_torch_recursion_serves_with_and_without_gradients_and_an_unfactorable_batch_falls_back(monkeypatch, make):
    seq = random_sequence(batch=3, steps=6, n_points=2, dtype=torch.float64, seed=9)
    calls = []
    real_update = dense.fused_update
    monkeypatch.setattr(dense, "fused_update", lambda *a, **k: calls.append(1) or real_update(*a, **k))
    rollout(make(), seq)
    assert calls  # gradients wanted: the torch recursion ran
    calls.clear()
    with torch.no_grad():
        rollout(make(), seq)
    assert calls  # no gradient and no kernel: the torch recursion too

    def unfactorable(*args, **kwargs):
        raise dense.Unfactorable("test")

    monkeypatch.setattr(dense, "fused_update", unfactorable)
    out = rollout(make(), seq)  # redone on the reference path
    torch.testing.assert_close(out[keys.POSTERIOR_STATE], rollout(_reference(make()), seq)[keys.POSTERIOR_STATE])


@torch.no_grad()
def test_inference_defers_a_non_factorable_float32_posterior_to_the_step_repair():
    # Without gradients the whole-sequence path serves where no kernel does (the oracle here),
    # but a float32 posterior that is not positive definite goes to the step path, which
    # repairs such tracks in float64.
    seq = random_sequence(batch=3, steps=6, n_points=2, seed=9)
    oracle, reference = OracleFilter(), _reference(OracleFilter())
    real = oracle.differentiable_sequence

    def broken(*args):
        out = real(*args)
        out[keys.POSTERIOR_COVARIANCE] = -out[keys.POSTERIOR_COVARIANCE]
        return out

    oracle.differentiable_sequence = broken
    out, expected = rollout(oracle, seq), rollout(reference, seq)
    assert torch.equal(out[keys.POSTERIOR_COVARIANCE], expected[keys.POSTERIOR_COVARIANCE])


def test_fast_paths_in_float32_with_a_nearly_singular_velocity_covariance():
    # Real clusters measure velocity by Doppler along one direction: R's velocity block has
    # variances ~4000 and ~0.25 (cond ~1e4). Reassociated in float32 a parallel scan missed the
    # float64 filter by hundreds of metres there and the IMM's float32 point fusion by metres;
    # the step itself misses by ~0.3-0.9 m. Both fast paths must stay within centimetres.
    seq = random_sequence(batch=32, steps=100, n_points=4, dtype=torch.float64, seed=17)
    angle = torch.rand(seq.batch_size, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * torch.pi
    rotation = torch.stack([torch.stack([angle.cos(), -angle.sin()], -1), torch.stack([angle.sin(), angle.cos()], -1)], -2)
    velocity = rotation @ torch.diag(torch.tensor([4000.0, 0.25], dtype=torch.float64)) @ rotation.mT
    R = seq[keys.MEASUREMENT_R].clone()
    R[..., 2:, 2:] = velocity[:, :, None]
    R[..., :2, 2:] = R[..., 2:, :2] = 0.0
    seq[keys.MEASUREMENT_R] = R
    single = seq.clone()
    for key in single.keys(True, True):
        if single.get(key).is_floating_point():
            single.set(key, single.get(key).float())
    for make in (lambda: KalmanFilter(ConstantAcceleration(0.5, learnable=True)), lambda: _imm().float(),
                 lambda: KalmanFilter(ConstantAcceleration(0.5, learnable=True), native=False), lambda: _imm(native=False).float()):
        exact = _reference(make().double())
        with torch.no_grad():
            expected = rollout(exact, seq, out_keys=[keys.POSTERIOR_STATE])[keys.POSTERIOR_STATE]
        fast = rollout(make().float(), single, out_keys=[keys.POSTERIOR_STATE])[keys.POSTERIOR_STATE]  # gradients on
        assert (fast.double() - expected).abs().max() < 0.05


class _OverflowingIMM(IMM):
    """An IMM whose float32 step overflows on the recorded window's second track (the one with
    y < -300 m), as the unrolled step of an earlier version did (the dense step no longer does)."""

    def step(self, z, R, mask, dt, is_init, state):
        out = super().step(z, R, mask, dt, is_init, state)
        if z.dtype == torch.float32:
            scale = torch.where(z[:, 0, 1] < -300, float("inf"), 1.0)
            for key in (keys.IMM_COVARIANCE, keys.POSTERIOR_COVARIANCE):
                out[key] = out[key] * scale.reshape(-1, *[1] * (out[key].ndim - 1))
        return out


def test_a_float32_track_repaired_in_float64_leaves_the_gradients_finite():
    # Recorded from the default corpus; the second track's float32 step goes non-finite, and the
    # float64 repair mends the outputs. Backward used to multiply those non-finite values by the
    # zero gradient the repair leaves there (0 * inf = NaN) and every parameter's gradient was
    # NaN: every training batch of the reference step was skipped.
    stored = torch.load(Path(__file__).parent / "data" / "imm_float32_nonfinite_window.pt")
    window = TensorDict({tuple(k.split("/")) if "/" in k else k: v for k, v in stored.items()}, batch_size=[2, 4])

    def overflowing(dtype, **kwargs):
        imm = _OverflowingIMM(models=_imm().models, learnable_transition=True, **kwargs)
        return imm.to(dtype)

    with torch.no_grad():
        unrepaired = rollout(overflowing(torch.float32, float64_fallback=False), window)
    assert not torch.isfinite(unrepaired[keys.IMM_COVARIANCE][1]).all()  # the case is real
    for tracks in (window, window[1:]):  # with a healthy track beside it, and alone
        gradients = []
        for dtype in (torch.float32, torch.float64):
            imm = overflowing(dtype)
            cast = tracks.apply(lambda t: t.to(dtype) if t.is_floating_point() else t)
            out = rollout(imm, cast, out_keys=[keys.POSTERIOR_STATE])
            gradients.append(torch.autograd.grad(out[keys.POSTERIOR_STATE][..., :2].square().sum(),
                                                 [p for p in imm.parameters() if p.requires_grad]))
        # The float32 forward on this window is off by 7e-6 of its scale (about 60 ulps); its
        # gradients pass through the nearly singular update the repair mends, which amplifies
        # that: measured 0.6e-3 to 2.8e-3 of each gradient's norm at ATen's default, AVX2 and
        # AVX-512 levels (the summation order differs). Per entry, small entries carry the same
        # absolute error, so the bound is on the norm: 1e-2 (3.5x the worst level) still fails a
        # gradient wrong by a percent, let alone NaN.
        for single, double in zip(*gradients):
            assert torch.isfinite(single).all()
            assert (single.double() - double).norm() <= 1e-2 * double.norm()
