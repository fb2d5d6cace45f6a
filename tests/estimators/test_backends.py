"""The one place that decides which code runs (estimators/backends.py): each estimator and
input gets the path its class declares, and that path is the one that runs."""

from __future__ import annotations

import pytest
import torch

from estimators import (IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, KalmanNet, OracleFilter,
                        UnscentedKalmanFilter, backends, dense, rollout)
from estimators.baseline import MeasurementBaseline
from estimators.measurements import RadarDetection
from estimators.ops import library
from estimators.testing import random_radar_sequence, random_sequence

KERNELS = library.available()


def _learnable_kf():
    return KalmanFilter(ConstantAcceleration(0.5, learnable=True))


# estimator, whether its parameters want gradients, the expected path with and without the kernels.
CASES = [
    ("KF", KalmanFilter, False, backends.SEQUENCE_KERNEL, backends.RECURSION),
    ("KF-native-off", lambda: KalmanFilter(native=False), False, backends.RECURSION, backends.RECURSION),
    ("KF-training", _learnable_kf, True, backends.RECURSION_OPERATOR, backends.RECURSION),
    ("KF-compiled", lambda: KalmanFilter(compile=True), False, backends.SEQUENCE_KERNEL, backends.STEPS),
    ("EKF-radar", lambda: KalmanFilter(measurement=RadarDetection()), False, backends.STEPS, backends.STEPS),
    ("UKF", lambda: UnscentedKalmanFilter(measurement=RadarDetection()), False, backends.STEPS, backends.STEPS),
    ("IMM", IMM, False, backends.SEQUENCE_KERNEL, backends.RECURSION),
    ("IMM-nine-models", lambda: IMM(models=[ConstantVelocity() for _ in range(9)]), False, backends.RECURSION,
     backends.RECURSION),
    ("oracle", OracleFilter, False, backends.RECURSION, backends.RECURSION),
    ("KalmanNet", KalmanNet, False, backends.SEQUENCE_KERNEL, backends.STEPS),
    ("KalmanNet-training", KalmanNet, True, backends.TRAINING_KERNEL, backends.STEPS),
    ("baseline", MeasurementBaseline, False, backends.STEPS, backends.STEPS),
]


@pytest.mark.parametrize("name, make, training, with_kernels, without_kernels", CASES, ids=[c[0] for c in CASES])
def test_sequence_path_is_what_the_class_declares(name, make, training, with_kernels, without_kernels, monkeypatch):
    estimator = make()
    radar = isinstance(getattr(estimator, "measurement", None), RadarDetection)
    seq = random_radar_sequence(batch=2, steps=3) if radar else random_sequence(batch=2, steps=3, n_points=2)
    inputs, carry, _ = estimator._flat_sequence(seq, None)
    tensors = [*inputs, *carry.values()]
    with torch.set_grad_enabled(training):
        assert backends.sequence_path(estimator, tensors, covariances=not training) == (
            with_kernels if KERNELS else without_kernels)
        monkeypatch.setattr(library, "available", lambda: False)
        assert backends.sequence_path(estimator, tensors, covariances=not training) == without_kernels


def test_the_chosen_path_is_the_one_that_runs(monkeypatch):
    # No kernels: the torch recursion runs (not the steps); a custom step: the steps run.
    monkeypatch.setattr(library, "available", lambda: False)
    calls = []
    real = dense.recursion
    monkeypatch.setattr(dense, "recursion", lambda *a, **k: calls.append("recursion") or real(*a, **k))
    seq = random_sequence(batch=2, steps=4, n_points=2, dtype=torch.float64)
    with torch.no_grad():
        rollout(KalmanFilter().double(), seq)
        assert calls == ["recursion"]

        class CustomStep(KalmanFilter):  # overrides an equation method: no whole-sequence form
            def step(self, *args):
                calls.append("step")
                return super().step(*args)

        rollout(CustomStep().double(), seq)
    assert calls == ["recursion"] + ["step"] * 4


@pytest.mark.parametrize("model, kind, turn_rate", [(ConstantVelocity(0.5), 0, 0.0), (ConstantAcceleration(2.0), 1, 0.0),
                                                     (ConstantTurn(-0.3, 0.7), 2, -0.3)], ids=["CV", "CA", "CT"])
def test_motion_models_tell_the_kernels_what_they_are(model, kind, turn_rate):
    got_kind, got_rate, std = model.kernel_args()
    assert (got_kind, got_rate) == (kind, turn_rate)
    torch.testing.assert_close(std, model.noise_std.detach())
    with pytest.raises(ValueError, match="no kernel computes"):
        type("Custom", (ConstantVelocity,), {"kernel_kind": None})().kernel_args()
