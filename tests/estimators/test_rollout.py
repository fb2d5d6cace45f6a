"""forward is one step; rollout equals calling it step by step; is_init resets mid-sequence."""

import pytest
import torch

from estimators import IMM, KalmanFilter, keys, rollout
from estimators.testing import random_sequence

ESTIMATORS = [KalmanFilter, IMM]
IDS = ["KalmanFilter", "IMM"]


@pytest.mark.parametrize("make", ESTIMATORS, ids=IDS)
def test_step_by_step_equals_rollout(make):
    estimator = make().double()
    seq = random_sequence(batch=4, steps=15, n_points=3, dtype=torch.float64, seed=5)
    full = rollout(estimator, seq)
    carried = {}
    for t in range(seq.batch_size[1]):
        step = seq[:, t].select(*keys.STEP_INPUT_KEYS)
        step.update(carried)
        out = estimator(step)
        carried = {k: out[k] for k in estimator.state_keys}
        for key in estimator.out_keys:
            torch.testing.assert_close(out[key], full[key][:, t], rtol=0, atol=0)


@pytest.mark.parametrize("make", ESTIMATORS, ids=IDS)
def test_reset_mid_sequence_equals_fresh_start(make):
    estimator = make().double()
    seq = random_sequence(batch=3, steps=20, n_points=2, dtype=torch.float64, seed=6)
    reset_at = 8
    seq[keys.IS_INIT][:, reset_at] = True
    seq[keys.MEASUREMENT_MASK][:, reset_at, 0] = True
    full = rollout(estimator, seq)
    fresh = rollout(estimator, seq[:, reset_at:])
    for key in estimator.out_keys:
        torch.testing.assert_close(full[key][:, reset_at:], fresh[key], rtol=0, atol=0)
    # And the reset really forgets: the step before it differs from a run without reset.
    seq[keys.IS_INIT][:, reset_at] = False
    continued = rollout(estimator, seq)
    assert not torch.allclose(continued[keys.POSTERIOR_STATE][:, reset_at], full[keys.POSTERIOR_STATE][:, reset_at])


@pytest.mark.parametrize("make", ESTIMATORS, ids=IDS)
def test_any_batch_shape(make):
    estimator = make()
    seq = random_sequence(batch=6, steps=5, n_points=2, seed=7)
    flat = rollout(estimator, seq)
    nested = rollout(estimator, seq.reshape(2, 3, 5))
    torch.testing.assert_close(nested[keys.POSTERIOR_STATE].reshape(6, 5, 6), flat[keys.POSTERIOR_STATE])


def test_rollout_rejects_empty_sequence():
    seq = random_sequence(batch=2, steps=3)
    with pytest.raises(ValueError, match="no steps"):
        rollout(KalmanFilter(), seq[:, :0])
