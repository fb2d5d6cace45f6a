"""Metric values equal hand-computed numpy values; the χ² interval equals tabulated values."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from estimators import keys
from estimators.metrics import EstimationMetrics, chi2_interval


@pytest.mark.parametrize("dof, lower, upper", [
    (1, 0.000982, 5.024), (2, 0.0506, 7.378), (4, 0.484, 11.143), (6, 1.237, 14.449), (10, 3.247, 20.483), (400, 346.48, 457.31),
], ids=lambda v: str(v))
def test_chi2_interval_matches_tables(dof, lower, upper):
    lo, hi = chi2_interval(dof)
    assert lo == pytest.approx(lower, rel=2e-3)
    assert hi == pytest.approx(upper, rel=2e-3)


def test_chi2_interval_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for dof in (3, 8, 40):
        for p in (0.9, 0.99):
            lo, hi = chi2_interval(dof, p)
            assert lo == pytest.approx(stats.chi2.ppf((1 - p) / 2, dof), rel=1e-9)
            assert hi == pytest.approx(stats.chi2.ppf(1 - (1 - p) / 2, dof), rel=1e-9)


def _fixed_case():
    rng = np.random.default_rng(0)
    B, T, P = 3, 4, 2
    target = rng.normal(size=(B, T, 6))
    estimate = target + rng.normal(scale=0.5, size=(B, T, 6))
    A = rng.normal(size=(B, T, 6, 6))
    cov = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(6)
    residual = rng.normal(size=(B, T, P, 4))
    Sa = rng.normal(size=(B, T, P, 4, 4))
    S = Sa @ np.swapaxes(Sa, -1, -2) + np.eye(4)
    target_mask = np.ones((B, T, 6), bool)
    target_mask[0, 1, 2:] = False  # position only at one step
    step_mask = np.ones((B, T), bool)
    step_mask[2, 3] = False  # padded step
    innovation_mask = rng.random((B, T, P)) < 0.7
    prior_state = target + rng.normal(scale=0.7, size=(B, T, 6))
    Pa = rng.normal(size=(B, T, 6, 6))
    prior_cov = Pa @ np.swapaxes(Pa, -1, -2) + np.eye(6)
    z = rng.normal(size=(B, T, P, 4))
    Ra = rng.normal(size=(B, T, P, 4, 4))
    R = Ra @ np.swapaxes(Ra, -1, -2) + 0.3 * np.eye(4)
    is_init = np.zeros((B, T, 1), bool)
    is_init[:, 0] = True
    velocity_rank = rng.integers(0, 3, (B, T))
    td = TensorDict({
        keys.PRIOR_STATE: torch.tensor(prior_state), keys.PRIOR_COVARIANCE: torch.tensor(prior_cov),
        keys.MEASUREMENT_Z: torch.tensor(z), keys.MEASUREMENT_R: torch.tensor(R), keys.IS_INIT: torch.tensor(is_init),
        keys.MEASUREMENT_VELOCITY_RANK: torch.tensor(velocity_rank),
        keys.TARGET_STATE: torch.tensor(target), keys.TARGET_MASK: torch.tensor(target_mask),
        keys.POSTERIOR_STATE: torch.tensor(estimate), keys.POSTERIOR_COVARIANCE: torch.tensor(cov),
        keys.POSTERIOR_COVARIANCE_KNOWN: torch.ones(B, T, 6, 6, dtype=torch.bool),
        keys.INNOVATION_RESIDUAL: torch.tensor(residual), keys.INNOVATION_COVARIANCE: torch.tensor(S),
        keys.INNOVATION_MASK: torch.tensor(innovation_mask), keys.STEP_MASK: torch.tensor(step_mask),
    }, batch_size=[B, T])
    return td, dict(target=target, estimate=estimate, cov=cov, residual=residual, S=S, target_mask=target_mask,
                    step_mask=step_mask, innovation_mask=innovation_mask, prior_state=prior_state, prior_cov=prior_cov,
                    z=z, R=R, is_init=is_init[..., 0], velocity_rank=velocity_rank)


def test_metrics_equal_numpy():
    td, a = _fixed_case()
    metric = EstimationMetrics()
    metric.update(td[:2])  # two updates must give the same as one
    metric.update(td[2:])
    result = metric.compute()
    err = a["target"] - a["estimate"]
    known = a["target_mask"] & a["step_mask"][..., None]
    for i, name in enumerate(keys.STATE_NAMES):
        e = err[..., i][known[..., i]]
        assert result[f"mae_{name}"] == pytest.approx(np.abs(e).mean(), rel=1e-12)
        assert result[f"sigma_{name}"] == pytest.approx(e.std(), rel=1e-9)  # of the signed error
    for name, part in (("position", slice(0, 2)), ("velocity", slice(2, 4)), ("acceleration", slice(4, 6))):
        both = known[..., part].all(-1)
        assert result[f"{name}_rmse"] == pytest.approx(np.sqrt((err[..., part] ** 2).sum(-1)[both].mean()), rel=1e-12)
    pv = known[..., :4].all(-1)
    nees = np.einsum("...i,...ij,...j->...", err[..., :4], np.linalg.inv(a["cov"][..., :4, :4]), err[..., :4])[pv]
    assert result["nees_mean"] == pytest.approx(nees.mean(), rel=1e-10)
    assert result["nees_inside_95"] == pytest.approx(((nees >= 0.484) & (nees <= 11.143)).mean())
    for name, part, in (("nees_position", slice(0, 2)), ("nees_velocity", slice(2, 4))):
        part_nees = np.einsum("...i,...ij,...j->...", err[..., part], np.linalg.inv(a["cov"][..., part, part]), err[..., part])[pv]
        assert result[f"{name}_mean"] == pytest.approx(part_nees.mean(), rel=1e-10)
    upd = a["innovation_mask"] & a["step_mask"][..., None]
    nis = np.einsum("...i,...ij,...j->...", a["residual"], np.linalg.inv(a["S"]), a["residual"])[upd]
    assert result["nis_update_mean"] == pytest.approx(nis.mean(), rel=1e-10)
    assert result["nis_update_inside_95"] == pytest.approx(((nis >= 0.484) & (nis <= 11.143)).mean())
    # Step NIS: the updated points fused by information, against the prior, 2 + rank dof.
    step_nis, dofs = [], []
    for b, t in zip(*np.nonzero(upd.any(-1) & ~a["is_init"])):
        used = upd[b, t]
        info = [np.linalg.inv(a["R"][b, t, j]) for j in np.flatnonzero(used)]
        fused_R = np.linalg.inv(sum(info))
        fused_z = fused_R @ sum(i @ a["z"][b, t, j] for i, j in zip(info, np.flatnonzero(used)))
        nu = fused_z - a["prior_state"][b, t, :4]
        step_nis.append(nu @ np.linalg.inv(a["prior_cov"][b, t, :4, :4] + fused_R) @ nu)
        dofs.append(2 + a["velocity_rank"][b, t])
    step_nis, dofs = np.array(step_nis), np.array(dofs)
    assert result["nis_mean"] == pytest.approx(step_nis.mean(), rel=1e-9)
    assert result["nis_dof_mean"] == pytest.approx(dofs.mean(), rel=1e-12)
    bounds = {d: chi2_interval(d) for d in (2, 3, 4)}
    inside = [bounds[d][0] <= v <= bounds[d][1] for v, d in zip(step_nis, dofs)]
    assert result["nis_inside_95"] == pytest.approx(np.mean(inside))
    volume = np.sqrt(np.linalg.det(a["cov"][..., :4, :4]))[a["step_mask"]]
    assert result["covariance_volume_geomean"] == pytest.approx(np.exp(np.log(volume).mean()), rel=1e-10)


def test_unknown_covariance_block_is_left_out_and_traces_kept():
    td, a = _fixed_case()
    known = td[keys.POSTERIOR_COVARIANCE_KNOWN].clone()
    known[0, :, 2, 2] = False  # track 0 cannot say its velocity covariance
    td[keys.POSTERIOR_COVARIANCE_KNOWN] = known
    metric = EstimationMetrics(keep_traces=True)
    metric.update(td)
    result = metric.compute()
    err = a["target"] - a["estimate"]
    pv = (a["target_mask"] & a["step_mask"][..., None])[..., :4].all(-1)
    pv[0] = False
    nees = np.einsum("...i,...ij,...j->...", err[..., :4], np.linalg.inv(a["cov"][..., :4, :4]), err[..., :4])[pv]
    assert result["nees_mean"] == pytest.approx(nees.mean(), rel=1e-10)
    traces = metric.traces()
    assert traces["nees"].shape == (a["step_mask"].sum(),)
    assert torch.isnan(traces["nees"][:4]).all()  # track 0's steps come first


def test_no_valid_data_gives_nan_not_zero():
    td, _ = _fixed_case()
    td[keys.TARGET_MASK] = torch.zeros_like(td[keys.TARGET_MASK])
    metric = EstimationMetrics()
    metric.update(td)
    assert np.isnan(metric.compute()["position_rmse"])


def _whiteness(estimator, seq):
    from estimators import rollout

    metric = EstimationMetrics()
    with torch.no_grad():
        metric.update(rollout(estimator, seq).update(seq))
    return metric.compute()


def test_innovation_whiteness_near_zero_for_the_true_model_and_not_for_a_wrong_one():
    from estimators import ConstantAcceleration, ConstantVelocity, KalmanFilter
    from estimators.testing import random_sequence

    # The generator's own motion (CA, acceleration increments of std 0.5) and R: white innovations.
    seq = random_sequence(batch=256, steps=60, n_points=2, dtype=torch.float64, seed=5, missed_probability=0.1)
    right = _whiteness(KalmanFilter(ConstantAcceleration(0.5)).double(), seq)
    pairs = 256 * 50 * 4  # about the pairs per lag times the dof: each lag's std is 1/sqrt of it
    for lag in range(1, 11):
        assert abs(right[f"innovation_autocorrelation_lag{lag}"]) < 5 / pairs**0.5, lag
    # A constant-velocity model with almost no noise lags the accelerating truth: its innovations
    # keep their sign from step to step.
    wrong = _whiteness(KalmanFilter(ConstantVelocity(0.01)).double(), seq)
    assert wrong["innovation_autocorrelation_lag1"] > 0.3
    assert wrong["innovation_autocorrelation_mean"] > 10 * abs(right["innovation_autocorrelation_mean"])


def test_innovation_whiteness_on_raw_detections_uses_each_steps_first_update():
    from estimators import ConstantAcceleration, KalmanFilter
    from estimators.measurements import RadarDetection
    from estimators.testing import random_radar_sequence

    seq = random_radar_sequence(batch=128, steps=60, dtype=torch.float64)
    out = _whiteness(KalmanFilter(ConstantAcceleration(0.5), RadarDetection()).double(), seq)
    assert all(np.isfinite(out[f"innovation_autocorrelation_lag{lag}"]) for lag in range(1, 11))
    assert abs(out["innovation_autocorrelation_lag1"]) < 0.1
