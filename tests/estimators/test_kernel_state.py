"""No kernel result depends on what ran before it in the process.

The operators keep memory between calls (the pool of large outputs, a sequence's thread-local
scratch), and KalmanNet's training tape pads tracks to whole SIMD blocks. A kernel that reads
a byte it did not write then returns whatever an earlier call of another dtype, shape or track
count left there: KalmanNet's float32 gradients went non-finite after a float64 call on CPUs
without AVX-512 (the tape was padded to AVX-512's width, wider than the blocks that write it).
Here every operator runs in one process after calls of the other dtype and of other shapes,
with the kernels' memory poisoned (``library.poison_memory``: every uninitialised byte NaN), and
each result is compared with the torch reference.

float32 results are held to the float32 torch path's own accuracy against float64
(``estimators.testing.assert_as_accurate_as``), which does not depend on the CPU's SIMD level.
"""

import pytest
import torch
from tensordict import TensorDict

from estimators import IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, KalmanNet, keys, rollout
from estimators.ops import library
from estimators.losses import distance_weighted_position_mse
from estimators.testing import assert_as_accurate_as, random_sequence

pytestmark = pytest.mark.skipif(library.compiler() is None or not library.available(), reason="no C++ compiler here")

# (dtype, tracks, steps, points): the dtype alternates and the track count crosses SIMD block
# (4 to 16 lanes) and sequence tile (256 tracks) boundaries, so each call meets pooled memory
# and scratch of another layout.
CALLS = [(torch.float64, 8, 10, 3), (torch.float32, 8, 10, 3), (torch.float64, 3, 7, 2), (torch.float32, 17, 5, 3),
         (torch.float32, 1, 3, 1), (torch.float64, 33, 5, 2), (torch.float32, 260, 2, 1)]


@pytest.fixture(autouse=True)
def poisoned():
    previous = library.poison_memory(True)
    yield
    library.poison_memory(previous)


def _sequence(dtype, n, steps, points, seed):
    seq = random_sequence(batch=n, steps=steps, n_points=points, dtype=dtype, seed=seed, missed_probability=0.2)
    if steps > 4:
        restart = seq[keys.IS_INIT][:, steps // 2]
        restart[::3] = seq[keys.MEASUREMENT_MASK][::3, steps // 2].any(-1, keepdim=True)  # resets mid-sequence
    return seq


def _assert_close(name, value, reference, truth, dtype):
    assert_as_accurate_as(value, reference if dtype == torch.float32 else truth, truth, name)


def _kalmannet(dtype, native_flag):
    torch.manual_seed(5)  # a random (not zero) initial gain: every weight's gradient is non-zero
    return KalmanNet(zero_initial_gain=False, native=native_flag).to(dtype)


def _kalmannet_training(model, seq):
    out = model.run_sequence(seq, covariances=False)
    loss = distance_weighted_position_mse(out[keys.POSTERIOR_STATE], seq[keys.TARGET_STATE], seq[keys.TARGET_RANGE])
    model.zero_grad()
    loss.backward()
    return out[keys.POSTERIOR_STATE].detach(), {n: p.grad.clone() for n, p in model.gain_network.named_parameters()}


def test_kalmannet_forward_and_training_are_independent_of_earlier_calls():
    for index, (dtype, n, steps, points) in enumerate(CALLS):
        seq = _sequence(dtype, n, steps, points, seed=index)
        seq64 = seq.apply(lambda t: t.double() if t.is_floating_point() else t)
        with torch.no_grad():
            truth = _kalmannet(torch.float64, False).run_sequence(seq64)
            reference = _kalmannet(dtype, False).run_sequence(seq)
            kernel = _kalmannet(dtype, True).run_sequence(seq)
        for key in (keys.POSTERIOR_STATE, keys.PRIOR_STATE, keys.KALMANNET_GAIN):
            _assert_close(f"call {index} {key}", kernel[key], reference[key], truth[key], dtype)
        # Implied covariances: NaN where unknown, the same entries on both paths.
        known = torch.isfinite(reference[keys.POSTERIOR_COVARIANCE])
        assert torch.equal(torch.isfinite(kernel[keys.POSTERIOR_COVARIANCE]), known), f"call {index}: unknown entries differ"

        truth_state, truth_grads = _kalmannet_training(_kalmannet(torch.float64, False), seq64)
        reference_state, reference_grads = _kalmannet_training(_kalmannet(dtype, False), seq)
        kernel_state, kernel_grads = _kalmannet_training(_kalmannet(dtype, True), seq)
        _assert_close(f"call {index} training state", kernel_state, reference_state, truth_state, dtype)
        for name, truth_grad in truth_grads.items():
            _assert_close(f"call {index} grad {name}", kernel_grads[name], reference_grads[name], truth_grad, dtype)


FILTERS = {
    "KF": lambda native_flag: KalmanFilter(ConstantAcceleration(0.6, learnable=True), native=native_flag),
    "IMM": lambda native_flag: IMM(models=[ConstantVelocity(0.5, learnable=True), ConstantAcceleration(0.7, learnable=True),
                                           ConstantTurn(0.35, 0.4, learnable=True)], learnable_transition=True,
                                   native=native_flag),
}


@pytest.mark.parametrize("name", list(FILTERS), ids=list(FILTERS))
def test_filter_operators_are_independent_of_earlier_calls(name):
    """filter_step (scan by scan), filter_sequence (rollout) and the differentiable recursion
    with its adjoint, each after calls of the other dtype and other track counts."""
    make = FILTERS[name]
    for index, (dtype, n, steps, points) in enumerate(CALLS):
        seq = _sequence(dtype, n, steps, points, seed=10 + index)
        seq64 = seq.apply(lambda t: t.double() if t.is_floating_point() else t)
        with torch.no_grad():
            truth = rollout(make(False).double(), seq64)
            reference = rollout(make(False).to(dtype), seq)
            sequence = rollout(make(True).to(dtype), seq)
            kernel = make(True).to(dtype)
            carried, steps_out = TensorDict({}, batch_size=[n]), []
            for t in range(steps):  # scan by scan, the state carried in the tensordict
                out = kernel(seq[:, t].select(*keys.STEP_INPUT_KEYS).update(carried))
                carried = out.select(*kernel.state_keys)
                steps_out.append(out[keys.POSTERIOR_STATE])
        scan = torch.stack(steps_out, 1)
        for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.PRIOR_STATE, keys.INNOVATION_LOG_LIKELIHOOD):
            _assert_close(f"call {index} sequence {key}", sequence[key], reference[key], truth[key], dtype)
        _assert_close(f"call {index} step by step", scan, reference[keys.POSTERIOR_STATE], truth[keys.POSTERIOR_STATE], dtype)

        gradients = []
        for model, data in ((make(False).double(), seq64), (make(False).to(dtype), seq), (make(True).to(dtype), seq)):
            if not model.native:
                model.differentiable_sequence = lambda *args: None  # the step-by-step torch reference
            out = rollout(model, data, out_keys=[keys.POSTERIOR_STATE])
            loss = out[keys.POSTERIOR_STATE][..., :4].square().mean()
            gradients.append(torch.autograd.grad(loss, [p for p in model.parameters() if p.requires_grad]))
        for k, (truth_grad, reference_grad, kernel_grad) in enumerate(zip(*gradients)):
            _assert_close(f"call {index} grad {k}", kernel_grad, reference_grad, truth_grad, dtype)
