"""Measurement models, the EKF and the UKF: against filterpy, textbook cases and the truth.

filterpy's filters are run step by step in float64 on the same detections, with the same
per-step ``F(dt)``, ``Q(dt)``, the same initial estimate and the same sequential order of a
step's points. One difference is configured away: filterpy's UKF updates with the sigma
points it propagated through ``fx`` in ``predict`` (they miss ``Q``) and reuses them, stale,
for a step's later points; kalmanbench draws them from each update's own prior, so the
test sets ``ukf.sigmas_f`` to those before every update.
"""

import math

import numpy as np
import pytest
import torch
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as FilterpyUKF
from tensordict import TensorDict

from estimators import (IMM, ConstantAcceleration, KalmanFilter, Position, PositionVelocity, RadarDetection,
                        SigmaPoints, UnscentedKalmanFilter, backends, keys, rollout)
from estimators.measurements import wrap_angle
from estimators.testing import random_radar_sequence, random_sequence
from estimators.equations import kalman_update as linearised_update, unscented_update

SENSOR = keys.MEASUREMENT_SENSOR_POSE
ACC_STD = 1.0
NOISE_STD = 0.5


def _radar_h(x, pose):
    dx, dy = x[0] - pose[0], x[1] - pose[1]
    r = math.hypot(dx, dy)
    azimuth = (math.atan2(dy, dx) - pose[2] + math.pi) % (2 * math.pi) - math.pi
    return np.array([r, azimuth, (dx * x[2] + dy * x[3]) / r])


def _radar_jacobian(x, pose):
    """Central differences: independent of the model's analytic Jacobian."""
    H = np.zeros((3, 6))
    for j in range(6):
        step = np.zeros(6)
        step[j] = 1e-6
        diff = _radar_h(x + step, pose) - _radar_h(x - step, pose)
        diff[1] = (diff[1] + math.pi) % (2 * math.pi) - math.pi
        H[:, j] = diff / 2e-6
    return H


def _residual(a, b):
    y = np.asarray(a, dtype=float) - b
    y[..., 1] = (y[..., 1] + math.pi) % (2 * math.pi) - math.pi
    return y


def _initial(z, R, pose, tangential_std):
    """Polar to Cartesian with its first-order covariance, in numpy."""
    r, bearing, rr = z[0], z[1] + pose[2], z[2]
    c, s = math.cos(bearing), math.sin(bearing)
    G = np.array([[c, -r * s, 0], [s, r * c, 0], [0, -rr * s, c], [0, rr * c, s]])
    x = np.zeros(6)
    x[:4] = [pose[0] + r * c, pose[1] + r * s, rr * c, rr * s]
    P = np.zeros((6, 6))
    t = np.array([0, 0, -s, c])
    P[:4, :4] = G @ R @ G.T + tangential_std**2 * np.outer(t, t)
    P[4:, 4:] = ACC_STD**2 * np.eye(2)
    return x, P


def _filterpy_run(seq, b, make, update):
    """One track through a filterpy filter: the posterior state and covariance of every step."""
    motion = ConstantAcceleration(NOISE_STD).double()
    z, R, mask = seq[keys.MEASUREMENT_Z][b].numpy(), seq[keys.MEASUREMENT_R][b].numpy(), seq[keys.MEASUREMENT_MASK][b].numpy()
    pose, dt = seq[SENSOR][b].numpy(), seq[keys.DT][b]
    states, covs = [], []
    f = None
    for t in range(len(dt)):
        points = list(np.flatnonzero(mask[t]))
        if t == 0:
            first = points.pop(0)
            f = make(*_initial(z[t, first], R[t, first], pose[t, first], RadarDetection().tangential_velocity_std))
        else:
            F, Q = (m.numpy() for m in motion(dt[t]))
            f.F, f.Q = F, Q
            f.predict()
        for p in points:
            update(f, z[t, p], R[t, p], pose[t, p])
        states.append(f.x.copy().reshape(6))
        covs.append(f.P.copy())
    return np.stack(states), np.stack(covs)


def test_ekf_equals_filterpy_extended_kalman_filter():
    seq = random_radar_sequence(batch=6, steps=25, n_points=3, dtype=torch.float64, seed=4)
    ours = rollout(KalmanFilter(ConstantAcceleration(NOISE_STD), RadarDetection(), ACC_STD).double(), seq)

    def make(x, P):
        f = ExtendedKalmanFilter(dim_x=6, dim_z=3)
        f.x, f.P = x.reshape(6, 1), P
        return f

    def update(f, z, R, pose):
        f.update(z.reshape(3, 1), lambda x: _radar_jacobian(x.reshape(6), pose), lambda x: _radar_h(x.reshape(6), pose).reshape(3, 1),
                 R=R, residual=lambda a, b: _residual(a.reshape(3), b.reshape(3)).reshape(3, 1))

    for b in range(6):
        states, covs = _filterpy_run(seq, b, make, update)
        # The reference Jacobian is a central difference (its error ~1e-8 relative).
        np.testing.assert_allclose(ours[keys.POSTERIOR_STATE][b].numpy(), states, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(ours[keys.POSTERIOR_COVARIANCE][b].numpy(), covs, rtol=1e-6, atol=1e-7)


def test_ekf_equals_filterpy_with_the_analytic_jacobian_to_1e9():
    """The same comparison with the model's own Jacobian handed to filterpy: then only the
    filter's arithmetic differs, and it must agree to 1e-9."""
    seq = random_radar_sequence(batch=6, steps=25, n_points=3, dtype=torch.float64, seed=5)
    radar = RadarDetection()
    ours = rollout(KalmanFilter(ConstantAcceleration(NOISE_STD), radar, ACC_STD).double(), seq)

    def make(x, P):
        f = ExtendedKalmanFilter(dim_x=6, dim_z=3)
        f.x, f.P = x.reshape(6, 1), P
        return f

    def jacobian(x, pose):
        return radar.jacobian(torch.from_numpy(x.reshape(6)), {SENSOR: torch.from_numpy(pose)}).numpy()

    def update(f, z, R, pose):
        f.update(z.reshape(3, 1), lambda x: jacobian(x, pose), lambda x: _radar_h(x.reshape(6), pose).reshape(3, 1),
                 R=R, residual=lambda a, b: _residual(a.reshape(3), b.reshape(3)).reshape(3, 1))

    for b in range(6):
        states, covs = _filterpy_run(seq, b, make, update)
        np.testing.assert_allclose(ours[keys.POSTERIOR_STATE][b].numpy(), states, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours[keys.POSTERIOR_COVARIANCE][b].numpy(), covs, rtol=0, atol=1e-9)


@pytest.mark.parametrize("alpha,beta,kappa", [(0.5, 2.0, 0.0), (1.0, 2.0, -3.0 + 6.0)], ids=["a0.5", "a1-k3"])
def test_ukf_equals_filterpy_unscented_kalman_filter(alpha, beta, kappa):
    seq = random_radar_sequence(batch=5, steps=25, n_points=3, dtype=torch.float64, seed=6)
    ours = rollout(UnscentedKalmanFilter(ConstantAcceleration(NOISE_STD), RadarDetection(), alpha, beta, kappa,
                                         initial_acceleration_std=ACC_STD).double(), seq)

    def z_mean(sigmas, weights):  # angles relative to the first point, as the model's mean
        return sigmas[0] + weights @ _residual(sigmas, sigmas[0])

    def make(x, P):
        points = MerweScaledSigmaPoints(6, alpha=alpha, beta=beta, kappa=kappa)
        f = FilterpyUKF(dim_x=6, dim_z=3, dt=0.1, hx=None, fx=lambda x, dt: f.F @ x, points=points,
                        z_mean_fn=z_mean, residual_z=_residual)
        f.x, f.P = x, P
        return f

    def update(f, z, R, pose):
        f.sigmas_f = f.points_fn.sigma_points(f.x, f.P)
        f.update(z, R=R, hx=lambda x: _radar_h(x, pose))

    for b in range(5):
        states, covs = _filterpy_run(seq, b, make, update)
        np.testing.assert_allclose(ours[keys.POSTERIOR_STATE][b].numpy(), states, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours[keys.POSTERIOR_COVARIANCE][b].numpy(), covs, rtol=0, atol=1e-9)


def test_position_velocity_through_the_model_path_gives_todays_numbers():
    """The torch step (the EKF's, with the default model) equals the kernels, and the default
    keeps the fused kernel."""
    seq = random_sequence(batch=6, steps=12, n_points=3, dtype=torch.float64, seed=2)
    for estimator in (KalmanFilter().double(), IMM().double()):
        assert estimator.fast_paths_apply()
        assert backends.step_path(estimator, [seq[keys.MEASUREMENT_Z]]) == backends.NATIVE
        fast = rollout(estimator, seq)

        class Generic(type(estimator)):  # the same equations, but not the kernels' class
            def fast_paths_apply(self):
                return False

        generic = Generic(measurement=PositionVelocity()).double()
        assert backends.step_path(generic, [seq[keys.MEASUREMENT_Z]]) == backends.EAGER
        slow = rollout(generic, seq)
        for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.PRIOR_COVARIANCE, keys.INNOVATION_RESIDUAL,
                    keys.INNOVATION_COVARIANCE, keys.INNOVATION_LOG_LIKELIHOOD):
            torch.testing.assert_close(slow[key], fast[key], rtol=0, atol=1e-10, msg=f"{type(estimator).__name__} {key}")


def test_position_only_filter_equals_the_textbook_kalman_filter():
    """``H = [I₂ 0]``: the linear model's update is the exact Kalman update (numpy's)."""
    seq = random_sequence(batch=4, steps=10, n_points=2, dtype=torch.float64, seed=8)
    seq.set(keys.MEASUREMENT_Z, seq[keys.MEASUREMENT_Z][..., :2].contiguous())
    seq.set(keys.MEASUREMENT_R, seq[keys.MEASUREMENT_R][..., :2, :2].contiguous())
    model = Position(initial_velocity_std=7.0)
    out = rollout(KalmanFilter(ConstantAcceleration(NOISE_STD), model, ACC_STD).double(), seq)
    H = np.eye(2, 6)
    motion = ConstantAcceleration(NOISE_STD).double()
    for b in range(4):
        z, R, mask = seq[keys.MEASUREMENT_Z][b].numpy(), seq[keys.MEASUREMENT_R][b].numpy(), seq[keys.MEASUREMENT_MASK][b].numpy()
        for t in range(10):
            points = list(np.flatnonzero(mask[t]))
            if t == 0:
                first = points.pop(0)
                x = np.zeros(6)
                x[:2] = z[0, first]
                P = np.diag([0, 0, 49.0, 49.0, ACC_STD**2, ACC_STD**2])
                P[:2, :2] = R[0, first]
            else:
                F, Q = (m.numpy() for m in motion(seq[keys.DT][b, t]))
                x, P = F @ x, F @ P @ F.T + Q
            for p in points:
                S = H @ P @ H.T + R[t, p]
                K = P @ H.T @ np.linalg.inv(S)
                x = x + K @ (z[t, p] - H @ x)
                P = (np.eye(6) - K @ H) @ P
            np.testing.assert_allclose(out[keys.POSTERIOR_STATE][b, t].numpy(), x, atol=1e-9)
            np.testing.assert_allclose(out[keys.POSTERIOR_COVARIANCE][b, t].numpy(), P, atol=1e-9)
    assert out[keys.INNOVATION_RESIDUAL].shape[-1] == 2


def _nees(seq, out) -> torch.Tensor:
    error = (seq[keys.TARGET_STATE] - out[keys.POSTERIOR_STATE])[..., :4]
    cov = out[keys.POSTERIOR_COVARIANCE][..., :4, :4]
    return (error.unsqueeze(-2) @ torch.linalg.solve(cov, error.unsqueeze(-1)))[..., 0, 0]


@pytest.mark.parametrize("estimator", [
    lambda: KalmanFilter(ConstantAcceleration(0.5), RadarDetection(), initial_acceleration_std=1.0),
    lambda: UnscentedKalmanFilter(ConstantAcceleration(0.5), RadarDetection(), initial_acceleration_std=1.0),
], ids=["EKF", "UKF"])
def test_correctly_specified_filters_on_polar_detections_are_consistent(estimator):
    """Point targets seen as raw detections, the filter's models those of the simulation: the
    mean NEES of position and velocity (4 dof) after the first 10 steps is about 4."""
    seq = random_radar_sequence(batch=1500, steps=50, n_points=2, dtype=torch.float64, seed=3)
    nees = _nees(seq, rollout(estimator().double(), seq))[:, 10:]
    assert 3.5 <= nees.mean().item() <= 4.5, nees.mean().item()


def test_misspecified_noise_is_caught_by_the_same_check():
    """The consistency check can fail: claim a tenth of the detections' true noise."""
    seq = random_radar_sequence(batch=400, steps=50, n_points=2, dtype=torch.float64, seed=3)
    seq.set(keys.MEASUREMENT_R, seq[keys.MEASUREMENT_R] / 100)
    nees = _nees(seq, rollout(KalmanFilter(ConstantAcceleration(0.5), RadarDetection(), 1.0).double(), seq))[:, 10:]
    assert nees.mean().item() > 10


def test_azimuth_residual_wraps_at_pi():
    radar = RadarDetection()
    behind = torch.tensor([[-20.0, 0.01, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)  # azimuth just below +pi
    pose = torch.zeros(1, 3, dtype=torch.float64)
    predicted = radar.h(behind, {SENSOR: pose})
    assert predicted[0, 1].item() == pytest.approx(math.pi - 0.0005, abs=1e-6)
    z = torch.tensor([[20.0, -math.pi + 0.0005, 0.0]], dtype=torch.float64)  # just above -pi
    assert radar.residual(z, predicted)[0, 1].item() == pytest.approx(0.001, abs=1e-9)
    assert wrap_angle(torch.tensor([math.pi, -math.pi, 3 * math.pi])).tolist() == pytest.approx([-math.pi] * 3)
    # Through both updates: the target is where the prior says, so the state barely moves.
    P = torch.diag(torch.tensor([1.0, 1.0, 1.0, 1.0, 0.1, 0.1], dtype=torch.float64))[None]
    R = torch.diag(torch.tensor([0.01, 1e-4, 0.01], dtype=torch.float64))[None]
    valid = torch.ones(1, dtype=torch.bool)
    for out in (linearised_update(behind, P, z, R, valid, radar, {SENSOR: pose}),
                unscented_update(behind, P, z, R, valid, radar, {SENSOR: pose}, SigmaPoints(1.0, 2.0, 0.0))):
        assert out["residual"][0, 1].abs().item() < 0.002
        assert (out["state"] - behind).abs().max().item() < 0.05


def test_radar_jacobian_equals_autograd():
    radar = RadarDetection()
    g = torch.Generator().manual_seed(0)
    states = torch.randn(20, 6, generator=g, dtype=torch.float64) * torch.tensor([30, 30, 5, 5, 1, 1])
    poses = torch.randn(20, 3, generator=g, dtype=torch.float64)
    for state, pose in zip(states, poses):
        expected = torch.autograd.functional.jacobian(lambda s: radar.h(s, {SENSOR: pose}), state)
        torch.testing.assert_close(radar.jacobian(state, {SENSOR: pose}), expected, rtol=1e-10, atol=1e-12)


def test_radar_initial_state_is_the_polar_conversion():
    radar = RadarDetection(tangential_velocity_std=5.0)
    z = torch.tensor([[30.0, 0.3, -4.0]], dtype=torch.float64)
    R = torch.diag(torch.tensor([0.04, 1e-4, 0.01], dtype=torch.float64))[None]
    pose = torch.tensor([[3.9, 0.7, 0.44]], dtype=torch.float64)
    mean, cov = radar.initial_state(z, R, {SENSOR: pose})
    x, P = _initial(z[0].numpy(), R[0].numpy(), pose[0].numpy(), 5.0)
    np.testing.assert_allclose(mean[0].numpy(), x[:4], atol=1e-12)
    np.testing.assert_allclose(cov[0].numpy(), P[:4, :4], atol=1e-12)
    # The detection predicted back from its own conversion is itself.
    torch.testing.assert_close(radar.h(torch.cat([mean, torch.zeros(1, 2, dtype=torch.float64)], -1), {SENSOR: pose}), z)


def test_gradcheck_through_an_ekf_step():
    radar = RadarDetection()
    state = torch.tensor([[25.0, 8.0, -3.0, 1.0, 0.2, 0.0]], dtype=torch.float64, requires_grad=True)
    P = (torch.eye(6, dtype=torch.float64) + 0.1 * torch.ones(6, 6, dtype=torch.float64))[None].requires_grad_()
    z = torch.tensor([[26.0, 0.35, -2.5]], dtype=torch.float64, requires_grad=True)
    R = torch.diag(torch.tensor([0.04, 1e-3, 0.02], dtype=torch.float64))[None].requires_grad_()
    pose = torch.tensor([[3.9, 0.7, 0.0]], dtype=torch.float64, requires_grad=True)
    valid = torch.ones(1, dtype=torch.bool)

    def step(state, P, z, R, pose):
        out = linearised_update(state, 0.5 * (P + P.mT), z, 0.5 * (R + R.mT), valid, radar, {SENSOR: pose})
        return out["state"], out["covariance"], out["log_likelihood"]

    assert torch.autograd.gradcheck(step, (state, P, z, R, pose))
    # And into a motion model's learnable noise, through a whole EKF rollout.
    kf = KalmanFilter(ConstantAcceleration(0.5, learnable=True), radar, 1.0).double()
    seq = random_radar_sequence(batch=3, steps=6, n_points=2, dtype=torch.float64, seed=1)
    loss = rollout(kf, seq)[keys.POSTERIOR_STATE].square().sum()
    (grad,) = torch.autograd.grad(loss, kf.motion.log_noise_std)
    assert torch.isfinite(grad) and grad != 0


def test_imm_with_one_ekf_mode_is_the_ekf():
    seq = random_radar_sequence(batch=8, steps=20, n_points=2, dtype=torch.float64, seed=9)
    kf = rollout(KalmanFilter(ConstantAcceleration(0.5), RadarDetection(), 1.0).double(), seq)
    imm = rollout(IMM([ConstantAcceleration(0.5)], measurement=RadarDetection(), initial_acceleration_std=1.0).double(), seq)
    for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE, keys.INNOVATION_RESIDUAL, keys.INNOVATION_COVARIANCE,
                keys.INNOVATION_LOG_LIKELIHOOD):
        torch.testing.assert_close(imm[key], kf[key], rtol=0, atol=1e-9, msg=str(key))


def test_imm_mixes_ekf_and_ukf_modes_and_stays_consistent():
    seq = random_radar_sequence(batch=600, steps=40, n_points=2, dtype=torch.float64, seed=10)
    for sigma_points in (None, SigmaPoints()):
        imm = IMM(measurement=RadarDetection(), sigma_points=sigma_points, initial_acceleration_std=1.0).double()
        out = rollout(imm, seq)
        assert torch.allclose(out[keys.IMM_PROBABILITIES].sum(-1), torch.ones((), dtype=torch.float64))
        nees = _nees(seq, out)[:, 10:].mean().item()
        assert 2.5 < nees < 6.0, nees  # CA is the truth's model; the other modes make it no worse than this


def test_missing_context_and_wrong_dimension_are_named():
    seq = random_radar_sequence(batch=2, steps=3)
    kf = KalmanFilter(measurement=RadarDetection())
    assert SENSOR in kf.in_keys
    with pytest.raises(ValueError, match="sensor_pose.*RadarDetection needs it"):
        kf(seq[:, 0].exclude(SENSOR))
    with pytest.raises(ValueError, match=r"expected \[\*B, P, 4\] \(PositionVelocity"):
        KalmanFilter(measurement=PositionVelocity())(seq[:, 0])
    bad = seq[:, 0].clone()
    bad.set(SENSOR, torch.full_like(bad[SENSOR], float("nan")))
    with pytest.raises(ValueError, match="sensor_pose.*non-finite"):
        kf(bad)


def test_input_spec_describes_the_model():
    kf = KalmanFilter(measurement=RadarDetection())
    spec = kf.input_spec((2,), 2)
    step = random_radar_sequence(batch=2, steps=3)[:, 0]
    assert keys.spec_mismatches(spec, step) == []
    assert spec[SENSOR].shape == (2, 2, 3) and spec[keys.MEASUREMENT_R].shape == (2, 2, 3, 3)


def test_single_step_scan_by_scan_equals_rollout():
    """A perception pipeline calls the EKF scan by scan; it is the same as rollout."""
    seq = random_radar_sequence(batch=4, steps=8, n_points=2, dtype=torch.float64, seed=12)
    ukf = UnscentedKalmanFilter(measurement=RadarDetection()).double()
    whole = rollout(ukf, seq)
    state = None
    for t in range(8):
        step = seq[:, t].select(*ukf.in_keys, strict=False)
        if state is not None:
            step.update(state)
        out = ukf(step)
        state = out.select(*ukf.state_keys)
        torch.testing.assert_close(out[keys.POSTERIOR_STATE], whole[keys.POSTERIOR_STATE][:, t])
    assert isinstance(out, TensorDict)


def test_nis_of_raw_detections_matches_its_degrees_of_freedom():
    """The metric's NIS for a 3-D measurement: per update χ²(3); per step the sum over its
    updates, χ²(3k). A correctly specified EKF meets both; a misspecified R does not."""
    from estimators.metrics import EstimationMetrics

    seq = random_radar_sequence(batch=600, steps=40, n_points=2, dtype=torch.float64, seed=13)
    results = []
    for scale in (1.0, 0.25):
        claimed = seq.clone()
        claimed.set(keys.MEASUREMENT_R, seq[keys.MEASUREMENT_R] * scale)
        metric = EstimationMetrics()
        out = rollout(KalmanFilter(ConstantAcceleration(0.5), RadarDetection(), 1.0).double(), claimed)
        metric.update(claimed.update(out)[:, 10:])
        results.append(metric.compute())
    right, wrong = results
    assert right["nis_update_mean"] == pytest.approx(3.0, rel=0.05)
    assert right["nis_mean"] == pytest.approx(right["nis_dof_mean"], rel=0.05)
    assert 3.0 < right["nis_dof_mean"] < 6.0  # one or two detections a step
    assert wrong["nis_update_mean"] > 4.0
