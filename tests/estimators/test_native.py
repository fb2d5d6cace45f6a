"""The fused CPU kernel (estimators.ops) against the torch reference, and when it runs."""

import warnings

import pytest
import torch
from tensordict import TensorDict

from estimators import (
    IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, Estimator, KalmanFilter, KalmanNet, MotionModel, OracleFilter,
    backends, keys, rollout,
)
from estimators.equations import is_positive_definite
from estimators.ops import filters, library
from estimators.ops import kalmannet as ops_kalmannet
from estimators.testing import assert_as_accurate_as, random_sequence

ESTIMATORS = {
    "KalmanFilter-CA": lambda **kw: KalmanFilter(**kw),
    "KalmanFilter-CT": lambda **kw: KalmanFilter(motion=ConstantTurn(0.6, noise_std=0.8), **kw),
    "KalmanFilter-CV": lambda **kw: KalmanFilter(motion=ConstantVelocity(1.3), initial_acceleration_std=0.5, **kw),
    "IMM-default": lambda **kw: IMM(**kw),
    "IMM-three": lambda **kw: IMM(models=[ConstantVelocity(0.3), ConstantTurn(0.0, 0.4), ConstantAcceleration(2.0)],
                                  transition=[[0.8, 0.15, 0.05], [0.1, 0.7, 0.2], [0.0, 0.3, 0.7]],
                                  initial_probabilities=[0.5, 0.0, 0.5], **kw),
}


# Without a C++ compiler there is no kernel and the torch path serves (with a warning).
pytestmark = pytest.mark.skipif(library.compiler() is None, reason="no C++ compiler here")


def test_kernel_builds_here():
    """Where there is a compiler, a build failure must show up, not pass as the torch path."""
    assert library.available()


def _sequence(dtype):
    seq = random_sequence(batch=2 * 19, steps=24, n_points=3, dtype=dtype, seed=3, missed_probability=0.2)
    seq[keys.IS_INIT][::5, 11] = True  # resets mid-sequence
    return seq.reshape(2, 19, 24)  # a 2-D batch


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("name", list(ESTIMATORS), ids=list(ESTIMATORS))
def test_native_equals_torch_on_every_output(name, dtype):
    seq = _sequence(dtype)
    with torch.no_grad():
        reference = rollout(ESTIMATORS[name](native=False).to(dtype), seq)
        fused = rollout(ESTIMATORS[name](native=True).to(dtype), seq)
        truth = rollout(ESTIMATORS[name](native=False).double(), _double(seq))
    _assert_same_outputs(fused, reference, truth)


def _double(seq):
    return seq.apply(lambda t: t.double() if t.is_floating_point() else t)


def _assert_same_outputs(fused, reference, truth):
    """Every output: float64 equal to the reference; float32 as accurate as the float32 reference
    against the float64 one (a bound that follows from float32's error, on any CPU)."""
    assert set(fused.keys(True, True)) == set(reference.keys(True, True))
    for key in reference.keys(True, True):
        if reference[key].is_floating_point():
            assert_as_accurate_as(fused[key], reference[key], truth[key], str(key))
        else:
            assert torch.equal(fused[key], reference[key]), key


def _count_calls(monkeypatch, name: str, module=filters, calls=None, steps=lambda *args: 1) -> list:
    """Records ``steps(*args)`` entries per call of ``module.name``."""
    calls = [] if calls is None else calls
    original = getattr(module, name)

    def counting(*args, **kwargs):
        calls.extend([1] * steps(*args))
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, counting)
    return calls


@pytest.fixture
def spy(monkeypatch):
    """Kernel steps run: one per run_step call, T per run_sequence call (z is [N, T, P, 4])."""
    calls = _count_calls(monkeypatch, "run_step")
    return _count_calls(monkeypatch, "run_sequence", calls=calls, steps=lambda models, z, *rest: z.shape[1])


@pytest.fixture
def kalmannet_spy(monkeypatch):
    return _count_calls(monkeypatch, "run_kalmannet", ops_kalmannet)


def test_gradients_take_the_torch_path(spy):
    seq = random_sequence(batch=3, steps=4, n_points=2)
    learnable = KalmanFilter(motion=ConstantAcceleration(1.0, learnable=True))
    out = rollout(learnable, seq)
    assert not spy and out[keys.POSTERIOR_STATE].requires_grad
    out[keys.POSTERIOR_STATE].sum().backward()
    assert learnable.motion.log_noise_std.grad is not None
    with torch.no_grad():
        rollout(learnable, seq)
    assert len(spy) == 4  # no gradient wanted: the kernel, once per step


@pytest.mark.parametrize("estimator", [
    KalmanFilter(native=False),
    OracleFilter(),  # a subclass overriding the step's equations
    KalmanFilter(motion=type("Custom", (ConstantVelocity,), {"transition": ConstantAcceleration.transition})()),
    IMM(models=[ConstantVelocity() for _ in range(9)]),  # more models than the kernel holds
    KalmanFilter(motion=type("Custom", (ConstantVelocity,), {"process_noise": lambda self, dt: MotionModel.process_noise(self, dt)})()),
], ids=["switched-off", "oracle-equations", "custom-transition", "nine-models", "custom-noise"])
def test_kernel_is_not_used_where_it_does_not_apply(estimator, spy):
    with torch.no_grad():
        rollout(estimator, random_sequence(batch=2, steps=3, n_points=1))
    assert not spy


class _LoggingKalmanFilter(KalmanFilter):
    """A subclass that changes no equation: it keeps the kernel."""

    calls = 0

    def native_sequence(self, inputs, carry, wanted=None):
        self.calls += 1
        return super().native_sequence(inputs, carry, wanted)


class _ScaledStepKalmanFilter(KalmanFilter):
    """A subclass overriding the step with an equivalent one, and saying so."""

    def step(self, *args):
        return super().step(*args)


def test_backend_is_chosen_by_the_registry_and_a_subclass_can_join(spy):
    seq = random_sequence(batch=2, steps=3, n_points=1)
    logging, scaled = _LoggingKalmanFilter(), _ScaledStepKalmanFilter()
    with torch.no_grad():
        rollout(logging, seq)
        assert len(spy) == 3 and logging.calls == 1  # its own method ran, on the kernel
        assert backends.implementation(scaled) is None  # an overridden equation: the reference
        rollout(scaled, seq)
        assert len(spy) == 3
        backends.register(_ScaledStepKalmanFilter)  # it joins KalmanFilter's kernel
        try:
            assert backends.implementation(scaled) is KalmanFilter
            rollout(scaled, seq)
            assert len(spy) == 6
        finally:
            del backends._REGISTRY[_ScaledStepKalmanFilter]
    inputs = [seq[keys.MEASUREMENT_Z][:, 0]]
    assert backends.step_path(logging, inputs) == backends.NATIVE
    assert backends.step_path(KalmanFilter(native=False), inputs) == backends.EAGER
    assert backends.step_path(KalmanFilter(compile=True, native=False), inputs) == backends.COMPILED
    with pytest.raises(ValueError, match="no registered base"):
        backends.register(type("Alone", (Estimator,), {}))


def test_float32_fallback_repairs_what_float32_cannot_represent():
    """A diffuse, correlated prior (P0 ~ 1e4) meeting precise correlated points (R ~ 1e-8 to
    1e-4): for about 1% of such tracks float32's posterior is not factorable; the kernel
    recomputes those in float64 and casts back, as the torch path does."""
    g = torch.Generator().manual_seed(0)
    batch = 2000
    A, B = torch.randn(batch, 2, 4, 4, generator=g), torch.randn(batch, 6, 6, generator=g)
    R = 10 ** (-8 + 4 * torch.rand(batch, 1, 1, 1, generator=g)) * (A @ A.mT + 0.01 * torch.eye(4))
    inputs = (1e-3 * torch.randn(batch, 2, 4, generator=g), R, torch.ones(batch, 2, dtype=torch.bool),
              torch.full((batch,), 0.07), torch.zeros(batch, dtype=torch.bool))
    previous = {keys.POSTERIOR_STATE: torch.zeros(batch, 6), keys.POSTERIOR_COVARIANCE: 1e4 * (B @ B.mT / 6 + 1e-3 * torch.eye(6))}

    def step(fallback, dtype=torch.float32):
        cast = lambda t: t.to(dtype) if t.is_floating_point() else t
        return filters.run_step([ConstantAcceleration()], *map(cast, inputs), 9.0, fallback,
                               {k: cast(v) for k, v in previous.items()})

    broken = ~is_positive_definite(step(fallback=False)[keys.POSTERIOR_COVARIANCE])
    assert 5 < broken.sum() < 100  # the case is real, and rare
    repaired, exact = step(fallback=True), step(fallback=False, dtype=torch.float64)
    assert is_positive_definite(repaired[keys.POSTERIOR_COVARIANCE]).all()
    torch.testing.assert_close(repaired[keys.POSTERIOR_COVARIANCE][broken].double(), exact[keys.POSTERIOR_COVARIANCE][broken],
                               rtol=1e-5, atol=1e-9)


def test_a_failed_build_warns_and_the_torch_path_runs(tmp_path, monkeypatch, spy):
    broken = tmp_path / "filters.cpp"
    broken.write_text("this is not C++\n")
    monkeypatch.setattr(library, "SOURCES", (broken, *library.SOURCES[1:]))
    monkeypatch.setenv("KALMANBENCH_CACHE", str(tmp_path / "cache"))
    library._loaded.cache_clear()
    try:
        with pytest.warns(UserWarning, match="native kernels unavailable"):
            assert not library.available()
        seq = random_sequence(batch=2, steps=3, n_points=2, dtype=torch.float64)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("error")
            out = rollout(KalmanFilter().double(), seq)
            reference = rollout(KalmanFilter(native=False).double(), seq)
        assert not spy
        # Without the kernel the whole-sequence scan runs: the reference step's result up to rounding.
        torch.testing.assert_close(out[keys.POSTERIOR_STATE], reference[keys.POSTERIOR_STATE], rtol=1e-10, atol=1e-10)
        assert not list((tmp_path / "cache").glob("*.tmp")), "a failed build left a partial file"
    finally:
        library._loaded.cache_clear()


def test_switched_off_by_environment(monkeypatch):
    monkeypatch.setenv("KALMANBENCH_NATIVE", "0")
    library._loaded.cache_clear()
    try:
        assert not library.available()
    finally:
        monkeypatch.delenv("KALMANBENCH_NATIVE")
        library._loaded.cache_clear()
    assert library.available()


def test_one_step_forward_matches_with_state_in_the_tensordict():
    """A perception pipeline calls forward scan by scan: state read from and written to the td."""
    seq = random_sequence(batch=5, steps=6, n_points=2, dtype=torch.float64)
    fused, reference = IMM().double(), IMM(native=False).double()
    carried = TensorDict({}, batch_size=[5])
    with torch.no_grad():
        for t in range(6):
            step = seq[:, t].select(*keys.STEP_INPUT_KEYS).update(carried)
            a, b = fused(step.clone()), reference(step.clone())
            for key in fused.out_keys:
                torch.testing.assert_close(a[key], b[key], rtol=1e-10, atol=1e-10)
            carried = a.select(*fused.state_keys)


# KalmanNet: the kernel runs the whole recurrence and the implied covariances (inference only).

def _kalmannet(dtype, **kwargs) -> KalmanNet:
    torch.manual_seed(5)  # a random (not zero) initial gain, and units other than SI
    return KalmanNet(zero_initial_gain=False, state_scale=[2.0, 2.0, 1.0, 1.0, 0.5, 0.5], **kwargs).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("path", ["run_sequence", "step-by-step", "carried-state", "no-covariances"])
def test_kalmannet_kernel_equals_torch_on_every_output(path, dtype, kalmannet_spy):
    """2-D batch, 3 points per step with masked ones, missed steps, resets mid-sequence."""
    seq = _sequence(dtype)
    def run(model, seq):
        if path == "run_sequence":
            return model.run_sequence(seq)
        if path == "step-by-step":  # forward, one scan at a time
            return Estimator.run_sequence(model, seq)
        if path == "no-covariances":
            return model.run_sequence(seq, covariances=False)
        first = model.run_sequence(seq[..., :10])  # truncated windows: the second continues from the first's last state
        return torch.cat([first, model.run_sequence(seq[..., 10:], state=first[..., -1])], -1)

    with torch.no_grad():
        fused, reference = run(_kalmannet(dtype), seq), run(_kalmannet(dtype, native=False), seq)
        truth = run(_kalmannet(torch.float64, native=False), _double(seq))
    assert kalmannet_spy, "the kernel did not run"
    _assert_same_outputs(fused, reference, truth)


def _constant_gain_kalmannet(gain, native=True) -> KalmanNet:
    """A KalmanNet whose gain is ``gain`` whatever its inputs (FC2's output layer: zero weights, bias vec(K))."""
    torch.manual_seed(0)
    knet = KalmanNet(zero_initial_gain=True, native=native).double()
    with torch.no_grad():
        knet.gain_network.fc2[2].bias.copy_(torch.as_tensor(gain, dtype=torch.float64).flatten())
    return knet


@pytest.mark.parametrize("observed_gain", [
    torch.eye(4),                                   # I - HK = 0: S does not exist
    torch.eye(4) - torch.eye(4)[[1, 0, 3, 2]],      # I - HK a permutation: needs row pivoting
    torch.eye(4) - torch.diag(torch.tensor([-1.0, 2.0, 0.5, 3.0])),  # an indefinite S
], ids=["singular", "pivoting", "indefinite"])
def test_kalmannet_kernel_implied_covariance_edge_cases_equal_torch(observed_gain, kalmannet_spy):
    gain = torch.zeros(6, 4, dtype=torch.float64)
    gain[:4], gain[4:] = observed_gain, 0.3
    seq = random_sequence(batch=20, steps=6, n_points=2, dtype=torch.float64, seed=4)
    with torch.no_grad():
        fused = _constant_gain_kalmannet(gain).run_sequence(seq)
        reference = _constant_gain_kalmannet(gain, native=False).run_sequence(seq)
    assert len(kalmannet_spy) == 1
    _assert_same_outputs(fused, reference, reference)
    updated = seq[keys.MEASUREMENT_MASK] & ~seq[keys.IS_INIT]
    assert not fused[keys.KALMANNET_INNOVATION_VALID][updated].all(), "the case should make S invalid somewhere"


def test_kalmannet_gradients_and_subclasses_take_the_torch_path(kalmannet_spy):
    seq = random_sequence(batch=3, steps=5, n_points=2)
    knet = KalmanNet()
    out = knet.run_sequence(seq)
    assert not kalmannet_spy and out[keys.POSTERIOR_STATE].requires_grad  # training
    custom_step = type("Custom", (KalmanNet,), {"_step": lambda self, *args, **kwargs: KalmanNet._step(self, *args, **kwargs)})
    for model in (KalmanNet(native=False), custom_step()):
        with torch.no_grad():
            model.run_sequence(seq)
    assert not kalmannet_spy
    with torch.inference_mode():
        knet.run_sequence(seq)
        rollout(knet, seq)
        knet(seq[..., 0])
    assert len(kalmannet_spy) == 3


# KalmanNet training: the kernel's adjoint recurrence against torch's autograd.

def _training_gradients(model, seq):
    from estimators.losses import distance_weighted_position_mse

    out = model.run_sequence(seq, covariances=False)
    # Every differentiable output in the loss: states, prior, gains, residuals, hidden states, memory.
    loss = distance_weighted_position_mse(out[keys.POSTERIOR_STATE], seq[keys.TARGET_STATE], seq[keys.TARGET_RANGE])
    loss = loss + 0.1 * out[keys.KALMANNET_HIDDEN_Q].square().mean() + 0.2 * out[keys.KALMANNET_HIDDEN_SIGMA].mean()
    loss = loss + 0.3 * out[keys.KALMANNET_HIDDEN_S].mean() + 0.01 * out[keys.KALMANNET_GAIN].sum()
    loss = loss + 0.02 * out[keys.PRIOR_STATE].sum() + 0.03 * out[keys.INNOVATION_RESIDUAL].sum()
    loss = loss + 0.04 * out[keys.KALMANNET_PREVIOUS_POSTERIOR].sum() + 0.05 * out[keys.KALMANNET_LAST_PRIOR].sum()
    model.zero_grad()
    loss.backward()
    return out, {name: p.grad for name, p in model.gain_network.named_parameters()}


@pytest.mark.parametrize("carried", [False, True], ids=["fresh", "carried-state"])
def test_kalmannet_training_kernel_gradients_equal_autograd(carried, monkeypatch):
    """float64, 2-D batch, 3 points with masked ones, missed steps, resets, units other than SI."""
    calls = _count_calls(monkeypatch, "train_kalmannet", ops_kalmannet)
    seq = _sequence(torch.float64)
    state = None
    if carried:
        with torch.no_grad():
            state = _kalmannet(torch.float64, native=False).run_sequence(seq[..., :6])[..., -1]
        seq = seq[..., 6:]
    results = []
    for native_flag in (True, False):
        model = _kalmannet(torch.float64, native=native_flag)
        if carried:
            model.run_sequence = (lambda m: lambda s, covariances: KalmanNet.run_sequence(m, s, state=state, covariances=covariances))(model)
        results.append(_training_gradients(model, seq))
    assert len(calls) == 1, "the training kernel did not run (or ran for the reference)"
    (fused_out, fused_grads), (reference_out, reference_grads) = results
    for key in (keys.POSTERIOR_STATE, keys.PRIOR_STATE, keys.KALMANNET_GAIN, keys.KALMANNET_HIDDEN_S):
        torch.testing.assert_close(fused_out[key], reference_out[key], rtol=1e-9, atol=1e-9)
    for name, reference in reference_grads.items():
        assert reference is not None and reference.abs().max() > 0, name
        torch.testing.assert_close(fused_grads[name], reference, rtol=1e-8, atol=1e-10, msg=lambda m: f"{name}: {m}")


def test_kalmannet_training_kernel_float32_is_as_accurate_as_autograd():
    """Against float64 autograd, the float32 kernel's gradients err no more than float32 autograd's."""
    seq64 = _sequence(torch.float64)
    seq32 = seq64.apply(lambda t: t.float() if t.is_floating_point() else t)
    _, truth = _training_gradients(_kalmannet(torch.float64, native=False), seq64)
    _, kernel = _training_gradients(_kalmannet(torch.float32), seq32)
    _, torch32 = _training_gradients(_kalmannet(torch.float32, native=False), seq32)
    error = lambda grads: max(((grads[n].double() - g).abs().max() / g.abs().max()).item() for n, g in truth.items())
    assert error(kernel) < max(1e-4, 2 * error(torch32))


def test_kalmannet_training_kernel_only_where_only_weights_need_gradients(monkeypatch):
    calls = _count_calls(monkeypatch, "train_kalmannet", ops_kalmannet)
    seq = random_sequence(batch=3, steps=5, n_points=2)
    KalmanNet().run_sequence(seq)  # covariance outputs wanted: the torch path
    needs_grad = seq.clone()
    needs_grad[keys.MEASUREMENT_Z] = needs_grad[keys.MEASUREMENT_Z].requires_grad_(True)
    out = KalmanNet().run_sequence(needs_grad, covariances=False)  # a gradient for z: the torch path
    out[keys.POSTERIOR_STATE].sum().backward()
    assert needs_grad[keys.MEASUREMENT_Z].grad is not None and not calls
    KalmanNet().run_sequence(seq, covariances=False)
    assert len(calls) == 1


def test_kalmannet_training_kernel_second_backward_says_what_to_do():
    out = KalmanNet().run_sequence(random_sequence(batch=3, steps=4), covariances=False)
    loss = out[keys.POSTERIOR_STATE].sum()
    loss.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="one backward per forward"):
        loss.backward()


def test_kalmannet_training_kernel_detects_weights_changed_before_backward():
    knet = KalmanNet()
    out = knet.run_sequence(random_sequence(batch=3, steps=4), covariances=False)
    with torch.no_grad():
        knet.gain_network.fc2[0].weight.add_(1.0)  # e.g. an optimiser step between forward and backward
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        out[keys.POSTERIOR_STATE].sum().backward()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("make", [KalmanFilter, IMM], ids=["KF", "IMM"])
def test_sequence_path_equals_the_step_by_step_rollout(make, dtype):
    # rollout without gradients runs the kernel's step over time-major plain tensors; the
    # generic loop builds a tensordict per step: the same kernel, so the same bits.
    seq = random_sequence(batch=6, steps=15, n_points=3, dtype=dtype, seed=2).reshape(2, 3, 15)
    fast, reference = make().to(dtype), make().to(dtype)
    calls = []
    real = reference._native_sequence
    fast._native_sequence = lambda *a: calls.append(1) or real.__func__(fast, *a)
    reference._native_sequence = lambda *a: None
    reference._whole_sequence_checked = lambda *a: None  # step by step, the kernel's step each time
    with torch.no_grad():
        first = fast.run_sequence(seq[..., :7])
        outputs = [torch.cat([first, fast.run_sequence(seq[..., 7:], state=first[..., -1])], -1), rollout(reference, seq)]
    assert calls == [1, 1]
    assert set(outputs[0].keys(True, True)) == set(outputs[1].keys(True, True))
    for key in outputs[1].keys(True, True):
        assert torch.equal(outputs[0][key], outputs[1][key]), key
