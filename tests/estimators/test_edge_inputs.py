"""Edge inputs every estimator must take: no tracks at all, and dtypes it cannot compute in."""

from __future__ import annotations

import pytest
import torch

from estimators import IMM, ConstantAcceleration, KalmanFilter, KalmanNet, keys, rollout
from estimators.testing import random_sequence

ESTIMATORS = {
    "KF": KalmanFilter,
    "KF-torch": lambda: KalmanFilter(native=False),
    "KF-tuned": lambda: KalmanFilter(ConstantAcceleration(learnable=True)),
    "IMM": IMM,
    "IMM-torch": lambda: IMM(native=False),
    "KalmanNet": KalmanNet,
}


@pytest.mark.parametrize("make", ESTIMATORS.values(), ids=ESTIMATORS.keys())
def test_a_batch_of_zero_tracks_gives_empty_outputs(make):
    seq = random_sequence(batch=3, steps=4)[:0]
    estimator = make()
    out = rollout(estimator, seq)
    assert out.batch_size == torch.Size([0, 4])
    assert out[keys.POSTERIOR_STATE].shape == (0, 4, 6) and out[keys.POSTERIOR_COVARIANCE].shape == (0, 4, 6, 6)
    step = estimator(seq[:, 0])
    assert step[keys.POSTERIOR_STATE].shape == (0, 6)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("make", [KalmanFilter, IMM], ids=["KF", "IMM"])
def test_half_precision_is_refused_by_name(make, dtype):
    seq = random_sequence(batch=2, steps=3).apply(lambda t: t.to(dtype) if t.is_floating_point() else t)
    with pytest.raises(ValueError, match=r"\('measurement', 'z'\).*float16|\('measurement', 'z'\).*bfloat16") as err:
        rollout(make(), seq)
    assert "torch.float32" in str(err.value) and "torch.float64" in str(err.value)
