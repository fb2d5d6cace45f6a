"""The RTS smoother against filterpy's ``rts_smoother`` (an independent implementation), per
track, across a track's restart; the IMM's (Kim's) against the cases where it is exact; the
refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimators import (IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, UnscentedKalmanFilter,
                        keys, rollout)
from estimators.measurements import RadarDetection
from estimators.testing import random_radar_sequence, random_sequence


def _filterpy_smoothed(motion, out, sequence, track: int, steps: slice):
    from filterpy.kalman import rts_smoother

    # filterpy's module-level rts_smoother takes Fs[k], Qs[k] as the step from k to k + 1.
    dt = sequence.get(keys.DT)[track, steps][1:]
    Fs = np.stack([motion.double().transition(d).numpy() for d in dt] + [np.eye(6)])
    Qs = np.stack([motion.double().process_noise(d).numpy() for d in dt] + [np.eye(6)])
    x = out.get(keys.POSTERIOR_STATE)[track, steps].numpy()
    P = out.get(keys.POSTERIOR_COVARIANCE)[track, steps].numpy()
    smoothed_x, smoothed_P, _, _ = rts_smoother(x, P, Fs, Qs)
    return torch.as_tensor(smoothed_x), torch.as_tensor(smoothed_P)


@pytest.mark.parametrize("make, data", [
    (lambda: KalmanFilter(ConstantVelocity(1.0)), random_sequence),
    (lambda: KalmanFilter(ConstantAcceleration(0.5)), random_sequence),
    (lambda: UnscentedKalmanFilter(ConstantAcceleration(0.5), RadarDetection()), random_radar_sequence),
], ids=["kf-cv", "kf-ca", "ukf-radar"])
def test_smoother_equals_filterpys(make, data):
    estimator = make().double()
    sequence = data(batch=3, steps=30, n_points=2, dtype=torch.float64, seed=2)
    sequence[keys.IS_INIT][1, 12] = True  # track 1 restarts at step 12: two intervals
    out = rollout(estimator, sequence, smooth=True)
    for track, steps in ((0, slice(0, 30)), (1, slice(0, 12)), (1, slice(12, 30)), (2, slice(0, 30))):
        expected_x, expected_P = _filterpy_smoothed(estimator.motion, out, sequence, track, steps)
        torch.testing.assert_close(out.get(keys.SMOOTHED_STATE)[track, steps], expected_x, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(out.get(keys.SMOOTHED_COVARIANCE)[track, steps], expected_P, rtol=1e-9, atol=1e-9)


def test_smoothing_lowers_the_error_on_data_from_the_model():
    sequence = random_sequence(batch=256, steps=40, n_points=1, dtype=torch.float64, seed=4)
    out = rollout(KalmanFilter().double(), sequence, smooth=True, out_keys=[keys.POSTERIOR_STATE])
    truth = sequence.get(keys.TARGET_STATE)[..., :2]
    filtered = (out.get(keys.POSTERIOR_STATE)[..., :2] - truth).square().mean()
    smoothed = (out.get(keys.SMOOTHED_STATE)[..., :2] - truth).square().mean()
    assert float(smoothed) < 0.9 * float(filtered)
    assert set(out.keys(True, True)) == {keys.POSTERIOR_STATE, keys.SMOOTHED_STATE, keys.SMOOTHED_COVARIANCE}


def test_an_estimator_without_a_smoother_is_named():
    from estimators import KalmanNet

    with pytest.raises(ValueError, match="KalmanNet has no smoother"):
        rollout(KalmanNet(), random_sequence(batch=2, steps=5), smooth=True)


def _restarting_sequence():
    sequence = random_sequence(batch=3, steps=30, n_points=2, dtype=torch.float64, seed=5)
    sequence[keys.IS_INIT][1, 12] = True  # track 1 restarts at step 12
    return sequence


def test_a_one_mode_imm_smoother_is_the_rts_smoother():
    sequence = _restarting_sequence()
    imm = rollout(IMM(models=[ConstantAcceleration(0.5)]).double(), sequence, smooth=True)
    kf = rollout(KalmanFilter(ConstantAcceleration(0.5)).double(), sequence, smooth=True)
    for key in (keys.SMOOTHED_STATE, keys.SMOOTHED_COVARIANCE):
        torch.testing.assert_close(imm.get(key), kf.get(key), rtol=1e-9, atol=1e-9, msg=str(key))
    assert torch.equal(imm.get(keys.SMOOTHED_IMM_PROBABILITIES), torch.ones(3, 30, 1, dtype=torch.float64))


def test_identical_modes_smooth_as_one():
    sequence = _restarting_sequence()
    twins = IMM(models=[ConstantVelocity(1.5), ConstantVelocity(1.5)], transition=[[0.9, 0.1], [0.3, 0.7]]).double()
    imm = rollout(twins, sequence, smooth=True)
    kf = rollout(KalmanFilter(ConstantVelocity(1.5)).double(), sequence, smooth=True)
    for key in (keys.SMOOTHED_STATE, keys.SMOOTHED_COVARIANCE):
        torch.testing.assert_close(imm.get(key), kf.get(key), rtol=1e-9, atol=1e-9, msg=str(key))


def test_without_switching_the_smoothed_mode_probabilities_are_each_models_evidence():
    """With p = I the IMM is a bank of Kalman filters, and the probability of each model given
    the whole interval is ``∝ μ₀ exp Σ log N(ν; 0, S)`` of that filter's own innovations, at
    every step of the interval."""
    motions = [ConstantVelocity(1.0), ConstantAcceleration(0.5), ConstantVelocity(4.0)]
    sequence = _restarting_sequence()
    imm = IMM(models=motions, transition=torch.eye(3), initial_probabilities=[0.5, 0.3, 0.2]).double()
    out = rollout(imm, sequence, smooth=True)
    banks = [rollout(KalmanFilter(m).double(), sequence) for m in motions]
    log_prior = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64).log()
    for track, steps in ((0, slice(0, 30)), (1, slice(0, 12)), (1, slice(12, 30)), (2, slice(0, 30))):
        evidence = torch.stack([b.get(keys.INNOVATION_LOG_LIKELIHOOD)[track, steps].sum() for b in banks])
        weights = torch.softmax(log_prior + evidence, -1)
        smoothed_modes = out.get(keys.SMOOTHED_IMM_PROBABILITIES)[track, steps]
        torch.testing.assert_close(smoothed_modes, weights.expand_as(smoothed_modes), rtol=1e-8, atol=1e-10)


def _exact_switching_smoother(models, transition, out, sequence):
    """The exact smoother of a switching linear model on a short sequence: every sequence of
    modes (r^T of them) filtered and RTS-smoothed as its own Kalman filter from the IMM's start,
    weighed by its prior (the chain's) times its measurements' likelihood. ``[B, T, 6]``."""
    import itertools

    from estimators.equations import kalman_update

    batch, steps = sequence.batch_size
    paths = torch.tensor(list(itertools.product(range(len(models)), repeat=steps - 1)))  # the modes of steps 1..T-1
    dt = sequence.get(keys.DT)
    z, R = sequence.get(keys.MEASUREMENT_Z)[:, :, 0], sequence.get(keys.MEASUREMENT_R)[:, :, 0]
    measurement = IMM().measurement
    smoothed = []
    for b in range(batch):
        F = torch.stack([torch.stack([m.double().transition(dt[b, t]) for m in models]) for t in range(steps)])
        Q = torch.stack([torch.stack([m.double().process_noise(dt[b, t]) for m in models]) for t in range(steps)])
        x = out.get(keys.POSTERIOR_STATE)[b, 0].expand(len(paths), 6)
        P = out.get(keys.POSTERIOR_COVARIANCE)[b, 0].expand(len(paths), 6, 6)
        log_weight = torch.log(torch.full((len(models),), 1.0 / len(models), dtype=torch.float64))[paths[:, 0]]
        xs, Ps, priors = [x], [P], [None]
        for t in range(1, steps):
            mode = paths[:, t - 1]
            if t > 1:
                log_weight = log_weight + transition[paths[:, t - 2], mode].log()
            prior_x, prior_P = (F[t, mode] @ x[..., None])[..., 0], F[t, mode] @ P @ F[t, mode].mT + Q[t, mode]
            done = kalman_update(prior_x, prior_P, z[b, t].expand(len(paths), 4), R[b, t].expand(len(paths), 4, 4),
                                 torch.ones(len(paths), dtype=torch.bool), measurement, {})
            x, P = done["state"], done["covariance"]
            log_weight = log_weight + done["log_likelihood"]
            xs.append(x), Ps.append(P), priors.append((prior_x, prior_P, F[t, mode]))
        smoothed_x = [xs[-1]]
        for t in range(steps - 2, -1, -1):
            prior_x, prior_P, Fm = priors[t + 1]
            gain = torch.linalg.solve(prior_P, Fm @ Ps[t]).mT
            smoothed_x.append(xs[t] + (gain @ (smoothed_x[-1] - prior_x)[..., None])[..., 0])
        weights = torch.softmax(log_weight, 0)
        smoothed.append((weights[:, None, None] * torch.stack(smoothed_x[::-1], 1)).sum(0))
    return torch.stack(smoothed)


def test_on_a_short_interval_the_imm_smoother_is_near_the_exact_one():
    """Against the exact smoother (every sequence of modes enumerated, 2^9 on 10 steps): the
    two-pass smoother lies far nearer it than the filter does."""
    models = [ConstantVelocity(0.3), ConstantTurn(turn_rate=0.6, noise_std=0.3)]
    transition = torch.tensor([[0.9, 0.1], [0.1, 0.9]], dtype=torch.float64)
    sequence, _ = _switching_tracks(batch=12, steps=10, turn_rate=0.6, seed=5, switch=0.1)
    out = rollout(IMM(models=models, transition=transition).double(), sequence, smooth=True)
    exact = _exact_switching_smoother(models, transition, out, sequence)
    off = lambda estimate: float((estimate[..., :4] - exact[..., :4]).square().mean().sqrt())
    # Measured: 0.038 against the filter's 0.34 (the CV and CT models' own RTS smoothers: 0.50, 0.74).
    assert off(out.get(keys.SMOOTHED_STATE)) < 0.2 * off(out.get(keys.POSTERIOR_STATE)), (
        off(out.get(keys.SMOOTHED_STATE)), off(out.get(keys.POSTERIOR_STATE)))


def test_the_imm_smoother_lowers_the_error_and_knows_the_mode_better():
    """Tracks that switch between a straight and a hard-turning motion, filtered by an IMM of
    the two: smoothing lowers the position error, and the smoothed mode probability of the
    true mode is higher than the filtered one."""
    sequence, true_mode = _switching_tracks(batch=64, steps=200, turn_rate=0.6, seed=3, switch=0.05)
    imm = IMM(models=[ConstantVelocity(0.3), ConstantTurn(turn_rate=0.6, noise_std=0.3)],
              transition=[[0.9, 0.1], [0.1, 0.9]]).double()
    out = rollout(imm, sequence, smooth=True)
    truth = sequence.get(keys.TARGET_STATE)[..., :2]
    filtered = (out.get(keys.POSTERIOR_STATE)[..., :2] - truth).square().sum(-1).mean()
    smoothed = (out.get(keys.SMOOTHED_STATE)[..., :2] - truth).square().sum(-1).mean()
    # Kim's smoother (an RTS step per pair of modes, collapsed each step) smoothed this 6 times worse.
    assert float(smoothed) < 0.5 * float(filtered), (float(smoothed), float(filtered))
    pick = lambda probabilities: probabilities.gather(-1, true_mode[..., None])[..., 0].mean()
    assert float(pick(out.get(keys.SMOOTHED_IMM_PROBABILITIES))) > float(pick(out.get(keys.IMM_PROBABILITIES))) + 0.05



def _switching_tracks(batch: int, steps: int, turn_rate: float, seed: int, switch: float = 0.05):
    """Tracks whose motion switches (probability ``switch`` a step) between constant velocity and a
    coordinated turn at ``turn_rate``, both with 0.3 m/s² noise, dt 0.1 s; one (x, y, vx, vy)
    point a step with R = diag(1, 1, 0.25, 0.25). The sequence and the true mode ``[B, T]``."""
    from estimators.testing import _sequence

    generator = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    dt = torch.full((batch, steps), 0.1, dtype=f64)
    models = [ConstantVelocity(0.3).double(), ConstantTurn(turn_rate, noise_std=0.3).double()]
    F = torch.stack([m.transition(torch.tensor(0.1, dtype=f64)) for m in models])
    noise = torch.stack([torch.linalg.cholesky(m.process_noise(torch.tensor(0.1, dtype=f64)) + 1e-12 * torch.eye(6, dtype=f64))
                         for m in models])
    x = torch.cat([20 * torch.randn(batch, 2, generator=generator, dtype=f64),
                   8 * torch.randn(batch, 2, generator=generator, dtype=f64), torch.zeros(batch, 2, dtype=f64)], -1)
    mode = torch.randint(0, 2, (batch,), generator=generator)
    truth, modes = [x], [mode]
    for _ in range(1, steps):
        mode = torch.where(torch.rand(batch, generator=generator) < switch, 1 - mode, mode)
        x = (F[mode] @ x[..., None])[..., 0] + (noise[mode] @ torch.randn(batch, 6, 1, generator=generator, dtype=f64))[..., 0]
        truth.append(x)
        modes.append(mode)
    truth = torch.stack(truth, 1)
    R = torch.diag(torch.tensor([1.0, 1.0, 0.25, 0.25], dtype=f64)).expand(batch, steps, 1, 4, 4)
    z = truth[:, :, None, :4] + torch.randn(batch, steps, 1, 4, generator=generator, dtype=f64) * R.diagonal(dim1=-2, dim2=-1).sqrt()
    mask = torch.ones(batch, steps, 1, dtype=torch.bool)
    return _sequence(z, R.clone(), mask, dt, truth, f64), torch.stack(modes, 1)


@pytest.mark.parametrize("sigma_points", [None, "unscented"], ids=["linearised", "unscented"])
def test_the_imm_smoother_runs_the_imms_own_radar_update(sigma_points):
    from estimators import SigmaPoints

    sequence = random_radar_sequence(batch=64, steps=40, n_points=2, dtype=torch.float64, seed=6)
    imm = IMM(measurement=RadarDetection(), sigma_points=SigmaPoints() if sigma_points else None).double()
    out = rollout(imm, sequence, smooth=True)
    truth = sequence.get(keys.TARGET_STATE)[..., :2]
    filtered = (out.get(keys.POSTERIOR_STATE)[..., :2] - truth).square().mean()
    smoothed = (out.get(keys.SMOOTHED_STATE)[..., :2] - truth).square().mean()
    assert float(smoothed) < 0.9 * float(filtered), (float(smoothed), float(filtered))



def test_the_imm_smoother_takes_out_keys():
    sequence = _restarting_sequence()
    imm = IMM().double()
    chosen = rollout(imm, sequence, smooth=True, out_keys=[keys.PRIOR_STATE])
    whole = rollout(imm, sequence, smooth=True)
    assert set(chosen.keys(True, True)) == {keys.PRIOR_STATE, keys.SMOOTHED_STATE, keys.SMOOTHED_COVARIANCE,
                                            keys.SMOOTHED_IMM_PROBABILITIES}
    torch.testing.assert_close(chosen.get(keys.SMOOTHED_STATE), whole.get(keys.SMOOTHED_STATE), rtol=0, atol=0)
