"""float64 parity with filterpy's KalmanFilter and IMMEstimator (an independent library).

A step's P points are sequential updates in kalmanbench; filterpy gets them stacked into one
4P-D measurement with a block-diagonal R, which is the same posterior and the same joint
likelihood when the points' noises are independent. Missed detections are checked against
the textbook in test_missed_detection.py, not against filterpy's update(None).
"""

import numpy as np
import pytest
import torch
from filterpy.kalman import IMMEstimator
from filterpy.kalman import KalmanFilter as FilterpyKF
from scipy.linalg import block_diag

from estimators import IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, keys, rollout
from estimators.testing import random_sequence

ACC_STD = 3.0  # the estimators' default initial acceleration std
# Both implementations of the step: the fused CPU kernel and the torch reference.
PATHS = pytest.mark.parametrize("native", [True, False], ids=["native", "torch"])


def _stacked(seq, b, t):
    """The real points of track b at step t as one stacked measurement for filterpy."""
    mask = seq[keys.MEASUREMENT_MASK][b, t].numpy()
    z = seq[keys.MEASUREMENT_Z][b, t].numpy()[mask]
    R = seq[keys.MEASUREMENT_R][b, t].numpy()[mask]
    H = np.hstack([np.eye(4), np.zeros((4, 2))])
    return z.reshape(-1), block_diag(*R), np.vstack([H] * len(z)), len(z)


def _filterpy_kf(x, P, dim_z=4):
    f = FilterpyKF(dim_x=6, dim_z=dim_z)
    f.x, f.P = x.copy(), P.copy()
    return f


def _initial(seq, b):
    """x0 = (first point, 0, 0), P0 = diag(R_first, σ_a² I): the estimators' rule."""
    first = int(np.argmax(seq[keys.MEASUREMENT_MASK][b, 0].numpy()))
    x = np.zeros(6)
    x[:4] = seq[keys.MEASUREMENT_Z][b, 0, first].numpy()
    P = np.zeros((6, 6))
    P[:4, :4] = seq[keys.MEASUREMENT_R][b, 0, first].numpy()
    P[4:, 4:] = ACC_STD**2 * np.eye(2)
    return x, P, first


def _update(f, seq, b, t, skip=None):
    mask = seq[keys.MEASUREMENT_MASK][b, t].clone()
    if skip is not None:
        mask[skip] = False
    if not mask.any():
        return
    z = seq[keys.MEASUREMENT_Z][b, t].numpy()[mask.numpy()]
    R = seq[keys.MEASUREMENT_R][b, t].numpy()[mask.numpy()]
    H = np.vstack([np.hstack([np.eye(4), np.zeros((4, 2))])] * len(z))
    filters = f.filters if isinstance(f, IMMEstimator) else [f]
    for kf in filters:
        kf.dim_z, kf.H, kf.R = 4 * len(z), H, block_diag(*R)
    f.update(z.reshape(-1))


def _sequence(seed):
    # No missed detections here: filterpy has no correct missed-detection update to compare.
    return random_sequence(batch=6, steps=25, n_points=3, dtype=torch.float64, seed=seed, missed_probability=0.0)


@PATHS
@pytest.mark.parametrize("motion", [ConstantAcceleration(0.7), ConstantVelocity(0.9), ConstantTurn(0.4, 0.6)], ids=["CA", "CV", "CT"])
def test_kalman_filter_matches_filterpy(motion, native):
    seq = _sequence(seed=1)
    ours = rollout(KalmanFilter(motion=motion.double(), native=native), seq)
    dt = seq[keys.DT].numpy()
    for b in range(seq.batch_size[0]):
        x, P, first = _initial(seq, b)
        f = _filterpy_kf(x, P)
        _update(f, seq, b, 0, skip=first)
        for t in range(seq.batch_size[1]):
            if t > 0:
                F, Q = motion.double()(torch.tensor(dt[b, t]))
                f.F, f.Q = F.numpy(), Q.numpy()
                f.predict()
                np.testing.assert_allclose(ours[keys.PRIOR_STATE][b, t].numpy(), f.x, rtol=0, atol=1e-9)
                np.testing.assert_allclose(ours[keys.PRIOR_COVARIANCE][b, t].numpy(), f.P, rtol=0, atol=1e-9)
                _update(f, seq, b, t)
            np.testing.assert_allclose(ours[keys.POSTERIOR_STATE][b, t].numpy(), f.x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ours[keys.POSTERIOR_COVARIANCE][b, t].numpy(), f.P, rtol=0, atol=1e-9)
            if t > 0:
                # The joint log-likelihood of the stacked measurement is the sum of the
                # sequential updates' log-likelihoods.
                total = ours[keys.INNOVATION_LOG_LIKELIHOOD][b, t].sum().item()
                assert total == pytest.approx(f.log_likelihood, abs=1e-9)


@PATHS
def test_imm_matches_filterpy(native):
    seq = _sequence(seed=2)
    # Step 0 holds one point only: filterpy applies c̄ = μ₀M in the update of the first
    # step, whereas a track's start has no transition yet. With one point there is no
    # update at step 0 in either.
    seq[keys.MEASUREMENT_MASK][:, 0] = torch.tensor([True, False, False])
    models = [ConstantVelocity(0.8), ConstantAcceleration(0.5), ConstantTurn(0.5, 0.6), ConstantTurn(-0.3, 0.7)]
    models = [m.double() for m in models]
    g = np.random.default_rng(0)
    transition = g.uniform(0.05, 1.0, (4, 4)) + 6 * np.eye(4)
    transition /= transition.sum(1, keepdims=True)
    initial = np.array([0.1, 0.2, 0.3, 0.4])
    imm = IMM(models=models, transition=transition.tolist(), initial_probabilities=initial.tolist(), native=native).double()
    ours = rollout(imm, seq)
    dt = seq[keys.DT].numpy()
    for b in range(seq.batch_size[0]):
        x, P, _ = _initial(seq, b)
        reference = IMMEstimator([_filterpy_kf(x, P) for _ in models], initial.copy(), transition)
        for t in range(seq.batch_size[1]):
            if t > 0:
                for f, model in zip(reference.filters, models):
                    F, Q = model(torch.tensor(dt[b, t]))
                    f.F, f.Q = F.numpy(), Q.numpy()
                reference.predict()
                # filterpy's x_prior weights the model-matched priors by the previous
                # posterior μ; the textbook (Bar-Shalom §11.6.6) weights them by the
                # predicted c̄, so the combined prior is checked against c̄ and the filters.
                cbar = reference.cbar
                x_prior = sum(c * f.x for c, f in zip(cbar, reference.filters))
                P_prior = sum(c * (f.P + np.outer(f.x - x_prior, f.x - x_prior)) for c, f in zip(cbar, reference.filters))
                np.testing.assert_allclose(ours[keys.PRIOR_STATE][b, t].numpy(), x_prior, atol=1e-9, rtol=0)
                np.testing.assert_allclose(ours[keys.PRIOR_COVARIANCE][b, t].numpy(), P_prior, atol=1e-9, rtol=0)
                np.testing.assert_allclose(ours[keys.IMM_PRIOR_PROBABILITIES][b, t].numpy(), cbar, atol=1e-9, rtol=0)
                _update(reference, seq, b, t)
            np.testing.assert_allclose(ours[keys.IMM_PROBABILITIES][b, t].numpy(), reference.mu, atol=1e-9, rtol=0)
            np.testing.assert_allclose(ours[keys.POSTERIOR_STATE][b, t].numpy(), reference.x, atol=1e-9, rtol=0)
            np.testing.assert_allclose(ours[keys.POSTERIOR_COVARIANCE][b, t].numpy(), reference.P, atol=1e-9, rtol=0)
            for j, f in enumerate(reference.filters):
                np.testing.assert_allclose(ours[keys.IMM_STATE][b, t, j].numpy(), f.x, atol=1e-9, rtol=0)
                np.testing.assert_allclose(ours[keys.IMM_COVARIANCE][b, t, j].numpy(), f.P, atol=1e-9, rtol=0)
