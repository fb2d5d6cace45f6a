"""float32 under ill-conditioning: R ~ 1e-6, P0 = 1e4·I, 10,000 steps."""

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from estimators import IMM, KalmanFilter, keys, rollout


PATHS = pytest.mark.parametrize("native", [True, False], ids=["native", "torch"])


# 10,000 steps scan by scan: minutes on the torch step (the Python-bound path), so slow there.
@pytest.mark.parametrize("native", [True, pytest.param(False, marks=pytest.mark.slow)], ids=["native", "torch"])
@pytest.mark.parametrize("make", [KalmanFilter, IMM], ids=["KalmanFilter", "IMM"])
def test_float32_stays_positive_definite(make, native):
    torch.manual_seed(0)
    batch, steps, n_points = 16, 10_000, 2
    estimator = make(validate=False, native=native)
    R = 1e-6 * torch.diag(torch.tensor([1.0, 2.0, 0.5, 3.0])).expand(batch, n_points, 4, 4).contiguous()
    state = {keys.POSTERIOR_STATE: torch.zeros(batch, 6), keys.POSTERIOR_COVARIANCE: 1e4 * torch.eye(6).expand(batch, 6, 6)}
    if make is IMM:
        r = len(estimator.models)
        state = {
            keys.IMM_PROBABILITIES: torch.full((batch, r), 1 / r),
            keys.IMM_STATE: torch.zeros(batch, r, 6),
            keys.IMM_COVARIANCE: 1e4 * torch.eye(6).expand(batch, r, 6, 6),
        }
    truth = torch.zeros(batch, 4)
    velocity = torch.randn(batch, 2)
    mask = torch.ones(batch, n_points, dtype=torch.bool)
    dt = torch.full((batch,), 0.07)
    is_init = torch.zeros(batch, 1, dtype=torch.bool)
    for t in range(steps):
        truth = torch.cat([truth[:, :2] + 0.07 * velocity, velocity], -1)
        z = truth[:, None, :] + 1e-3 * torch.randn(batch, n_points, 4)
        mask[:, 1] = (t % 3) != 0  # vary the number of updates
        td = TensorDict({keys.MEASUREMENT_Z: z, keys.MEASUREMENT_R: R, keys.MEASUREMENT_MASK: mask.clone(),
                         keys.DT: dt, keys.IS_INIT: is_init, **state}, batch_size=[batch])
        out = estimator(td)
        P = out[keys.POSTERIOR_COVARIANCE]
        assert torch.isfinite(P).all() and torch.isfinite(out[keys.POSTERIOR_STATE]).all(), f"non-finite at step {t}"
        assert torch.equal(P, P.mT), f"asymmetric covariance at step {t}"
        assert (torch.linalg.cholesky_ex(P).info == 0).all(), f"covariance not Cholesky-factorable at step {t}"
        state = {k: out[k] for k in estimator.state_keys}
    error = (out[keys.POSTERIOR_STATE][:, :2] - truth[:, :2]).abs().max()
    assert error < 1e-2


@PATHS
def test_imm_float32_keeps_every_model_factorable_on_a_recorded_window(native):
    """A converted window (3 points sharing a radial-only velocity: tangential std ~30 m/s,
    radial ~0.45) once made the CA model's float32 covariance indefinite (eigenvalue -6)
    and the next step NaN, while the combined posterior stayed factorable. The fallback now
    checks every model's covariance."""
    stored = torch.load(Path(__file__).parent / "data" / "imm_float32_window.pt")
    window = TensorDict({tuple(k.split("/")) if "/" in k else k: v for k, v in stored.items()}, batch_size=[1, 3])
    out = rollout(IMM(native=native), window)
    assert torch.isfinite(out[keys.POSTERIOR_STATE]).all()
    assert (torch.linalg.cholesky_ex(out[keys.IMM_COVARIANCE]).info == 0).all()
