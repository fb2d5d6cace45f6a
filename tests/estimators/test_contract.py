"""One contract for every estimator: the schema's keys in, the schema's keys out, the spec."""

import pytest
import torch

from estimators import IMM, KalmanFilter, Position, PositionVelocity, RadarDetection, UnscentedKalmanFilter, keys, rollout
from estimators.testing import random_radar_sequence, random_sequence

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


# --- every estimator that takes a measurement model, with every built-in model ------------------

def _position_sequence(**kwargs):
    seq = random_sequence(**kwargs)
    seq.set(keys.MEASUREMENT_Z, seq[keys.MEASUREMENT_Z][..., :2].contiguous())
    seq.set(keys.MEASUREMENT_R, seq[keys.MEASUREMENT_R][..., :2, :2].contiguous())
    return seq


MEASUREMENTS = {  # model, a sequence of its measurements
    "PositionVelocity": (PositionVelocity, random_sequence),
    "Position": (Position, _position_sequence),
    "RadarDetection": (RadarDetection, random_radar_sequence),
}
MODEL_ESTIMATORS = {"KalmanFilter": KalmanFilter, "UnscentedKalmanFilter": UnscentedKalmanFilter, "IMM": IMM}
PAIRS = [(e, m) for e in MODEL_ESTIMATORS for m in MEASUREMENTS]


@pytest.fixture(params=PAIRS, ids=[f"{e}-{m}" for e, m in PAIRS])
def measured(request):
    estimator, measurement = request.param
    model, sequence = MEASUREMENTS[measurement]
    return MODEL_ESTIMATORS[estimator](measurement=model()), sequence


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_every_measurement_model_passes_the_specs(measured, dtype):
    estimator, sequence = measured
    estimator = estimator.to(dtype)
    seq = sequence(batch=5, steps=6, n_points=3, dtype=dtype, seed=1)
    n = estimator.measurement.dim
    assert set(estimator.measurement.context_keys) <= set(estimator.in_keys)
    in_spec, out_spec = estimator.input_spec((5,), 3, dtype), estimator.output_spec((5,), 3, dtype=dtype)
    out = rollout(estimator, seq)
    for t in range(6):
        assert keys.spec_mismatches(in_spec, seq[:, t]) == []
        assert keys.spec_mismatches(out_spec, out[:, t]) == []
        assert out_spec.is_in(out[:, t])
    assert out[keys.INNOVATION_COVARIANCE].shape[-2:] == (n, n)
    assert torch.isfinite(out[keys.POSTERIOR_STATE]).all() and torch.isfinite(out[keys.POSTERIOR_COVARIANCE]).all()
    # One instance serves any batch.
    assert rollout(estimator, sequence(batch=2, steps=3, n_points=2, dtype=dtype, seed=2))[keys.POSTERIOR_STATE].shape == (2, 3, 6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_every_measurement_model_runs_on_cuda(measured):
    estimator, sequence = measured
    seq = sequence(batch=4, steps=5, n_points=2, dtype=torch.float64)
    out = rollout(estimator.double().to("cuda"), seq.to("cuda"))
    cpu = rollout(estimator.to("cpu"), seq)
    torch.testing.assert_close(out[keys.POSTERIOR_STATE].cpu(), cpu[keys.POSTERIOR_STATE], rtol=1e-6, atol=1e-6)
