"""The classical filters' study numbers do not depend on the float precision or the backend.

A step's b points used to be fused as if independent, which collapsed the velocity block of P
until a float32 filter drifted metres from its float64 answer. With the fused measurement
model the rows must agree to three significant digits in float32 and float64, on the native
kernel and on the torch path alike (the study runs float32 on the kernel).
"""

from __future__ import annotations

import pytest
import torch

from datamodules.clusters import ClusterWindows
from estimators import IMM, ConstantAcceleration, KalmanFilter
from recipes.evaluation import evaluate

FIELDS = ("position_rmse", "velocity_rmse", "nees_mean", "nis_mean")


@pytest.mark.parametrize("make", [lambda native: KalmanFilter(ConstantAcceleration(0.5), native=native),
                                  lambda native: IMM(native=native)], ids=["CA-KF", "IMM"])
def test_rows_agree_across_precision_and_backend(smoke_clusters, make):
    root, _ = smoke_clusters
    rows = {}
    for dtype in (torch.float32, torch.float64):
        for native in (True, False):
            batches = list(ClusterWindows(str(root), "validation", window=20, batch_size=64, dtype=dtype))
            estimator = make(native).to(dtype)
            rows[(dtype, native)], _ = evaluate(estimator, batches)
    reference = rows[(torch.float64, False)]
    for (dtype, native), row in rows.items():
        for field in FIELDS:
            assert row[field] == pytest.approx(reference[field], rel=5e-3), (dtype, native, field, row[field], reference[field])
