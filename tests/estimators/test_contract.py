"""One contract for every estimator: the schema's keys in, the schema's keys out, the spec."""

import pytest
import torch

from estimators import IMM, KalmanFilter, keys, rollout
from estimators.testing import random_sequence

ESTIMATORS = {"KalmanFilter": KalmanFilter, "IMM": IMM}
try:  # KalmanNet joins the contract where it exists.
    from estimators import KalmanNet

    ESTIMATORS["KalmanNet"] = KalmanNet
except ImportError:  # pragma: no cover - only before the KalmanNet module lands
    pass


@pytest.fixture(params=list(ESTIMATORS.values()), ids=list(ESTIMATORS))
def estimator(request):
    return request.param()


def test_keys(estimator):
    assert list(estimator.in_keys[: len(keys.STEP_INPUT_KEYS)]) == list(keys.STEP_INPUT_KEYS)
    assert set(keys.COMMON_OUTPUT_KEYS) <= set(estimator.out_keys)
    assert set(estimator.state_keys) <= set(estimator.out_keys)
    assert set(estimator.state_keys) <= set(estimator.in_keys)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_outputs_pass_the_spec(estimator, dtype):
    estimator = estimator.to(dtype) if dtype == torch.float64 else estimator
    seq = random_sequence(batch=5, steps=6, n_points=3, dtype=dtype, seed=1)
    out = rollout(estimator, seq)
    spec = estimator.output_spec((5,), 3, dtype=dtype)
    for t in range(6):
        step = out[:, t]
        assert keys.spec_mismatches(spec, step) == []
        assert spec.is_in(step)
        assert torch.isfinite(step[keys.POSTERIOR_STATE]).all()
    # The spec is strict: a wrong shape is named.
    bad = out[:, 0].clone()
    bad.set(keys.POSTERIOR_STATE, torch.zeros(5, 4, dtype=dtype), inplace=False)
    assert any("posterior" in p for p in keys.spec_mismatches(spec, bad))


def test_one_instance_serves_any_batch(estimator):
    for batch in (1, 7):
        out = rollout(estimator, random_sequence(batch=batch, steps=3, n_points=2, seed=batch))
        assert out[keys.POSTERIOR_STATE].shape == (batch, 3, 6)
    assert not any(isinstance(v, torch.Tensor) and v.shape[:1] == (7,) for v in vars(estimator).values())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runs_on_cuda(estimator):
    seq = random_sequence(batch=4, steps=5, n_points=2).to("cuda")
    out = rollout(estimator.to("cuda"), seq)
    assert out[keys.POSTERIOR_STATE].device.type == "cuda"
    cpu = rollout(estimator.to("cpu"), seq.to("cpu"))
    torch.testing.assert_close(out[keys.POSTERIOR_STATE].cpu(), cpu[keys.POSTERIOR_STATE], rtol=1e-3, atol=1e-3)


def test_scalar_flag_spec_is_accepted_by_torchrl():
    # A per-track flag with no batch dims is a scalar bool; torchrl's Binary wants n = 0 there.
    spec = keys.binary_spec((), None)
    assert spec.is_in(torch.tensor(True))
    assert keys.binary_spec((3, 2), None).shape == (3, 2)
