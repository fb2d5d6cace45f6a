"""KalmanNet: architecture, the covariance its gain implies, masking, resets, learning."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from estimators import Estimator, KalmanFilter, KalmanNet, keys, rollout
from estimators.implied_covariance import implied_covariance, normalised_innovation_squared
from estimators.equations import initial_estimate, kalman_update
from estimators.measurements import PositionVelocity
from estimators.gain_network import GainNetwork
from estimators.motion import ConstantAcceleration
from estimators.testing import random_covariance, random_sequence
from estimators.training import guarded_step, truncated_windows

HIDDEN = (keys.KALMANNET_HIDDEN_Q, keys.KALMANNET_HIDDEN_SIGMA, keys.KALMANNET_HIDDEN_S)
MEMORY = (keys.KALMANNET_LAST_POSTERIOR, keys.KALMANNET_PREVIOUS_POSTERIOR, keys.KALMANNET_LAST_PRIOR, keys.KALMANNET_LAST_MEASUREMENT)


def assert_same(a, b, keys_=None, atol=0.0):
    for key in keys_ or a.keys(True, True):
        x, y = a[key], b[key]
        if x.dtype == torch.bool:
            assert torch.equal(x, y), key
        else:
            torch.testing.assert_close(x, y, atol=atol, rtol=0 if atol == 0 else 1e-6, equal_nan=True, msg=str(key))


# --- architecture --------------------------------------------------------------------


def test_parameter_count_equals_reference_architecture():
    net = GainNetwork()
    assert sum(p.numel() for p in net.parameters()) == 187_788
    # KalmanNet itself adds no trainable parameters beyond the gain network.
    trainable = sum(p.numel() for p in KalmanNet(zero_initial_gain=False).parameters() if p.requires_grad)
    assert trainable == 187_788


def test_block_shapes_follow_design_table():
    net = GainNetwork()
    shapes = {
        "fc5": (6, 30), "fc6": (6, 30), "fc1": (36, 16), "fc7": (8, 40), "fc3": (40, 36), "fc4": (72, 36),
    }
    for name, (n_in, n_out) in shapes.items():
        linear = getattr(net, name)[0]
        assert (linear.in_features, linear.out_features) == (n_in, n_out), name
    assert (net.gru_q.input_size, net.gru_q.hidden_size) == (30, 36)
    assert (net.gru_sigma.input_size, net.gru_sigma.hidden_size) == (66, 36)
    assert (net.gru_s.input_size, net.gru_s.hidden_size) == (56, 16)
    assert (net.fc2[0].in_features, net.fc2[0].out_features, net.fc2[2].out_features) == (52, 2080, 24)


def test_network_equals_the_blocks_called_one_by_one():
    """The functional forward (no module dispatch) computes architecture #2 exactly (float64)."""
    torch.manual_seed(4)
    net = GainNetwork().double()
    feats = [torch.nn.functional.normalize(torch.randn(5, d, dtype=torch.float64), dim=-1) for d in (4, 4, 6, 6)]
    h_q, h_sigma, h_s = (torch.randn(5, d, dtype=torch.float64) for d in (36, 36, 16))
    gain, new_h_q, new_h_sigma, new_h_s = net(*feats, h_q, h_sigma, h_s)
    expected_q = net.gru_q(net.fc5(feats[3]), h_q)
    out_sigma = net.gru_sigma(torch.cat([expected_q, net.fc6(feats[2])], -1), h_sigma)
    expected_s = net.gru_s(torch.cat([net.fc1(out_sigma), net.fc7(torch.cat(feats[:2], -1))], -1), h_s)
    expected_gain = net.fc2(torch.cat([out_sigma, expected_s], -1))
    expected_sigma = net.fc4(torch.cat([out_sigma, net.fc3(torch.cat([expected_s, expected_gain], -1))], -1))
    for got, want in ((gain.flatten(1), expected_gain), (new_h_q, expected_q), (new_h_s, expected_s), (new_h_sigma, expected_sigma)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_hidden_sigma_is_fc4_output_not_gru_output():
    torch.manual_seed(0)
    net = GainNetwork()
    feats = [torch.nn.functional.normalize(torch.randn(3, d), dim=-1) for d in (4, 4, 6, 6)]
    h_q, h_sigma, h_s = torch.eye(6).flatten().expand(3, 36), torch.zeros(3, 36), torch.eye(4).flatten().expand(3, 16)
    gain, _, new_h_sigma, new_h_s = net(*feats, h_q, h_sigma, h_s)
    out_sigma = net.gru_sigma(torch.cat([net.gru_q(net.fc5(feats[3]), h_q), net.fc6(feats[2])], -1), h_sigma)
    expected = net.fc4(torch.cat([out_sigma, net.fc3(torch.cat([new_h_s, gain.flatten(1)], -1))], -1))
    torch.testing.assert_close(new_h_sigma, expected)
    assert (new_h_sigma >= 0).all()  # FC4 ends in a ReLU


def test_initial_hidden_states_and_first_step_features():
    knet = KalmanNet(initial_q=2.0, initial_s=3.0)
    seq = random_sequence(batch=2, steps=1, n_points=1)
    out = rollout(knet, seq)
    # One point at the init step is consumed by the initialisation: no update, hidden
    # states are the initial ones and the memory is x0 = (z, 0, 0).
    torch.testing.assert_close(out[keys.KALMANNET_HIDDEN_Q][:, 0], 2.0 * torch.eye(6).flatten().expand(2, 36))
    torch.testing.assert_close(out[keys.KALMANNET_HIDDEN_SIGMA][:, 0], torch.zeros(2, 36))
    torch.testing.assert_close(out[keys.KALMANNET_HIDDEN_S][:, 0], 3.0 * torch.eye(4).flatten().expand(2, 16))
    x0 = torch.cat([seq[keys.MEASUREMENT_Z][:, 0, 0], torch.zeros(2, 2)], -1)
    torch.testing.assert_close(out[keys.POSTERIOR_STATE][:, 0], x0)
    torch.testing.assert_close(out[keys.KALMANNET_LAST_POSTERIOR][:, 0], x0)
    assert not out[keys.INNOVATION_MASK].any()


def test_update_uses_motion_prior_and_network_gain():
    """One update by hand: x⁻ = F x⁺, features F1–F4, x⁺ = x⁻ + K(z − Hx⁻)."""
    torch.manual_seed(1)
    knet = KalmanNet(zero_initial_gain=False).double()
    seq = random_sequence(batch=3, steps=3, n_points=1, dtype=torch.float64, missed_probability=0.0)
    out = rollout(knet, seq)
    t = 2
    F = ConstantAcceleration().double().transition(seq[keys.DT][:, t])
    x_prev = out[keys.POSTERIOR_STATE][:, t - 1]
    prior = (F @ x_prev[..., None])[..., 0]
    torch.testing.assert_close(out[keys.PRIOR_STATE][:, t], prior)
    z = seq[keys.MEASUREMENT_Z][:, t, 0]
    prev = out[:, t - 1]
    feats = [
        z - prev[keys.KALMANNET_LAST_MEASUREMENT],
        z - prior[:, :4],
        prev[keys.KALMANNET_LAST_POSTERIOR] - prev[keys.KALMANNET_PREVIOUS_POSTERIOR],
        prev[keys.KALMANNET_LAST_POSTERIOR] - prev[keys.KALMANNET_LAST_PRIOR],
    ]
    feats = [torch.nn.functional.normalize(f, dim=-1, eps=1e-12) for f in feats]
    gain, h_q, h_sigma, h_s = knet.gain_network(*feats, *(prev[k] for k in HIDDEN))
    torch.testing.assert_close(out[keys.KALMANNET_GAIN][:, t, 0], gain)
    torch.testing.assert_close(out[keys.POSTERIOR_STATE][:, t], prior + (gain @ (z - prior[:, :4])[..., None])[..., 0])
    torch.testing.assert_close(out[keys.KALMANNET_HIDDEN_Q][:, t], h_q)
    torch.testing.assert_close(out[keys.KALMANNET_HIDDEN_SIGMA][:, t], h_sigma)
    torch.testing.assert_close(out[keys.KALMANNET_PREVIOUS_POSTERIOR][:, t], prev[keys.KALMANNET_LAST_POSTERIOR])
    torch.testing.assert_close(out[keys.KALMANNET_LAST_PRIOR][:, t], prior)


def test_state_scale_changes_units_not_the_filter_when_trivial():
    torch.manual_seed(2)
    base = KalmanNet(zero_initial_gain=False)
    scaled = KalmanNet(state_scale=[1.0] * 6)
    scaled.load_state_dict(base.state_dict(), strict=False)
    seq = random_sequence(batch=2, steps=6)
    assert_same(rollout(base, seq), rollout(scaled, seq), [keys.POSTERIOR_STATE], atol=1e-6)
    other = KalmanNet(state_scale=[1.0, 1.0, 5.0, 5.0, 2.0, 2.0])
    other.load_state_dict(base.state_dict(), strict=False)
    assert not torch.allclose(rollout(other, seq)[keys.POSTERIOR_STATE], rollout(base, seq)[keys.POSTERIOR_STATE])
    with pytest.raises(ValueError, match="state_scale"):
        KalmanNet(state_scale=[1.0, -1.0, 1, 1, 1, 1])


# --- the covariance implied by the gain -----------------------------------------------


def _kf_gain(prior_cov: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    S = prior_cov[..., :4, :4] + R
    return torch.linalg.solve(S, prior_cov[..., :4, :]).mT  # P⁻Hᵀ S⁻¹ (S symmetric)


def test_optimal_gain_reproduces_kalman_filter_covariances_float64():
    g = torch.Generator().manual_seed(0)
    f64 = torch.float64
    prior_cov = random_covariance((64,), 6, 3.0, g, f64)
    R = random_covariance((64,), 4, 0.5, g, f64)
    state, z = torch.randn(64, 6, generator=g, dtype=f64), torch.randn(64, 4, generator=g, dtype=f64)
    kf = kalman_update(state, prior_cov, z, R, torch.ones(64, dtype=torch.bool), PositionVelocity(), {})
    gain = _kf_gain(prior_cov, R)
    implied = implied_covariance(gain, R)
    tol = dict(atol=1e-10, rtol=0)
    torch.testing.assert_close(implied.innovation_covariance, kf["innovation_covariance"], **tol)
    torch.testing.assert_close(implied.posterior_observed, kf["covariance"][:, :4, :4], **tol)
    torch.testing.assert_close(implied.posterior_cross, kf["covariance"][:, 4:, :4], **tol)
    torch.testing.assert_close(implied.prior_observed, prior_cov[:, :4, :4], **tol)
    torch.testing.assert_close(implied.prior_cross, prior_cov[:, 4:, :4], **tol)
    assert implied.innovation_valid.all() and implied.posterior_valid.all()
    nis = normalised_innovation_squared(kf["residual"], gain, R)
    expected = (kf["residual"][:, None] @ torch.linalg.solve(kf["innovation_covariance"], kf["residual"][..., None]))[:, 0, 0]
    torch.testing.assert_close(nis, expected, atol=1e-10, rtol=1e-10)


def test_optimal_gain_through_schema_path_matches_kalman_filter():
    """Feed the KF's own gains into KalmanNet's covariance outputs: S and P⁺ obs block match."""
    f64 = torch.float64
    seq = random_sequence(batch=6, steps=12, n_points=3, dtype=f64, seed=3)
    kf_out = rollout(KalmanFilter(motion=ConstantAcceleration(noise_std=0.5), initial_acceleration_std=1.0).double(), seq)
    # Reconstruct every sequential update's prior covariance and gain from the KF run.
    prior_cov = kf_out[keys.PRIOR_COVARIANCE].clone()
    gains = torch.zeros(*seq.batch_size, 3, 6, 4, dtype=f64)
    R = seq[keys.MEASUREMENT_R]
    updates = kf_out[keys.INNOVATION_MASK]
    P = prior_cov
    for p in range(3):
        gain = _kf_gain(P, R[:, :, p])
        gains[:, :, p] = torch.where(updates[:, :, p, None, None], gain, torch.zeros_like(gain))
        P = kalman_update(torch.zeros(*seq.batch_size, 6, dtype=f64), P, torch.zeros(*seq.batch_size, 4, dtype=f64), R[:, :, p],
                          updates[:, :, p], PositionVelocity(), {})["covariance"]
    _, init_cov, _ = initial_estimate(seq[keys.MEASUREMENT_Z], R, seq[keys.MEASUREMENT_MASK], 1.0)
    residuals = kf_out[keys.INNOVATION_RESIDUAL]
    out = KalmanNet._covariance_outputs(gains, residuals, R, updates, seq[keys.IS_INIT][..., 0], init_cov)
    tol = dict(atol=1e-10, rtol=0)
    real = updates
    torch.testing.assert_close(out[keys.INNOVATION_COVARIANCE][real], kf_out[keys.INNOVATION_COVARIANCE][real], **tol)
    torch.testing.assert_close(out[keys.INNOVATION_LOG_LIKELIHOOD], kf_out[keys.INNOVATION_LOG_LIKELIHOOD], **tol)
    has = updates.any(-1)
    post, kf_post = out[keys.POSTERIOR_COVARIANCE], kf_out[keys.POSTERIOR_COVARIANCE]
    torch.testing.assert_close(post[has][:, :4, :4], kf_post[has][:, :4, :4], **tol)
    torch.testing.assert_close(post[has][:, 4:, :4], kf_post[has][:, 4:, :4], **tol)
    continuing = has & ~seq[keys.IS_INIT][..., 0]
    torch.testing.assert_close(out[keys.PRIOR_COVARIANCE][continuing][:, :4, :], kf_out[keys.PRIOR_COVARIANCE][continuing][:, :4, :], **tol)
    assert out[keys.KALMANNET_COVARIANCE_VALID][has].all()


def test_acceleration_block_unknown_and_missed_step_knows_nothing():
    seq = random_sequence(batch=4, steps=8, n_points=2, seed=4, missed_probability=0.0)
    seq[keys.MEASUREMENT_MASK][:, 5] = False  # a missed detection for everyone
    out = rollout(KalmanNet(zero_initial_gain=False), seq)
    known = out[keys.POSTERIOR_COVARIANCE_KNOWN]
    cov = out[keys.POSTERIOR_COVARIANCE]
    assert not known[..., 4:, 4:].any() and torch.isnan(cov[..., 4:, 4:]).all()
    assert known[:, 4, :4, :].all() and known[:, 4, 4:, :4].all()  # observed and cross blocks known
    assert not known[:, 5].any() and torch.isnan(cov[:, 5]).all()
    assert not out[keys.KALMANNET_COVARIANCE_VALID][:, 5].any()
    assert torch.isnan(out[keys.PRIOR_COVARIANCE][:, 5]).all()
    assert torch.isfinite(cov[known]).all()


def test_indefinite_implied_covariance_is_flagged():
    R = torch.eye(4, dtype=torch.float64).expand(3, 4, 4)
    gain = torch.zeros(3, 6, 4, dtype=torch.float64)
    gain[0, :4] = 0.5 * torch.eye(4)  # fine
    gain[1, :4] = -0.5 * torch.eye(4)  # HKR negative definite
    gain[2, :4] = torch.eye(4)  # I - HK singular: S does not exist
    implied = implied_covariance(gain, R)
    assert implied.posterior_valid.tolist() == [True, False, True]
    assert implied.innovation_valid.tolist() == [True, True, False]
    assert torch.isnan(implied.innovation_covariance[2]).all()


# --- masking, missed steps, resets -----------------------------------------------------


def test_masked_points_and_missed_steps_leave_hidden_state_unchanged():
    torch.manual_seed(5)
    knet = KalmanNet(zero_initial_gain=False)
    seq = random_sequence(batch=4, steps=10, n_points=3, seed=5)
    mask = seq[keys.MEASUREMENT_MASK]
    mask[:, 6] = False  # missed step
    mask[0, 7] = torch.tensor([False, True, False])  # only the middle point is real
    out = rollout(knet, seq)
    carried = (*HIDDEN, *MEMORY)
    assert_same(out[:, 6], out[:, 5], carried)
    # The missed step only predicts the state.
    F = knet.motion.transition(seq[keys.DT][:, 6])
    torch.testing.assert_close(out[keys.POSTERIOR_STATE][:, 6], (F @ out[keys.POSTERIOR_STATE][:, 5, :, None])[..., 0])
    # Same inputs with the masked points' values scrambled: nothing may change.
    scrambled = seq.clone()
    noise = 100 * torch.randn_like(scrambled[keys.MEASUREMENT_Z])
    scrambled[keys.MEASUREMENT_Z] = torch.where(mask[..., None], scrambled[keys.MEASUREMENT_Z], noise)
    assert_same(out, rollout(knet, scrambled))
    # Dropping the masked slots entirely (one point instead of three) gives the same step.
    single = seq[0:1, 7:8].clone()
    one_point = TensorDict({
        keys.MEASUREMENT_Z: single[keys.MEASUREMENT_Z][:, :, 1:2],
        keys.MEASUREMENT_R: single[keys.MEASUREMENT_R][:, :, 1:2],
        keys.MEASUREMENT_MASK: single[keys.MEASUREMENT_MASK][:, :, 1:2],
        keys.DT: single[keys.DT], keys.IS_INIT: single[keys.IS_INIT]}, batch_size=[1, 1])[:, 0]
    one_point.update(out[0:1, 6].select(*knet.state_keys))
    stepped = knet(one_point)
    assert_same(stepped, out[0:1, 7], [keys.POSTERIOR_STATE, *carried], atol=1e-6)


def test_reset_mid_sequence_equals_fresh_start():
    torch.manual_seed(6)
    knet = KalmanNet(zero_initial_gain=False)
    seq = random_sequence(batch=3, steps=16, n_points=2, seed=6)
    seq[keys.IS_INIT][:, 9] = True
    seq[keys.DT][:, 9] = 0.0
    seq[keys.MEASUREMENT_MASK][:, 9, 0] = True
    full = rollout(knet, seq)
    fresh = rollout(knet, seq[:, 9:].clone())
    assert_same(full[:, 9:], fresh)
    # Only the first track restarts: the others must not notice.
    partial = seq.clone()
    partial[keys.IS_INIT][1:, 9] = False
    partial[keys.DT][1:, 9] = seq[keys.DT][1:, 8]
    out = rollout(knet, partial)
    assert_same(out[0, 9:], fresh[0])
    untouched = seq.clone()
    untouched[keys.IS_INIT][:, 9] = False
    untouched[keys.DT][:, 9] = seq[keys.DT][:, 8]
    assert_same(out[1:], rollout(knet, untouched)[1:])


def test_run_sequence_equals_rollout_and_step_by_step():
    torch.manual_seed(7)
    knet = KalmanNet(zero_initial_gain=False)
    seq = random_sequence(batch=4, steps=12, n_points=3, seed=7)
    seq[keys.IS_INIT][1, 5] = True
    seq[keys.DT][1, 5] = 0.0
    seq[keys.MEASUREMENT_MASK][1, 5, 0] = True
    reference = Estimator.run_sequence(knet, seq)  # the generic step-by-step loop
    assert_same(rollout(knet, seq), reference, atol=1e-6)  # rollout takes KalmanNet's fast path
    # Truncated windows carry the state exactly: the same filtering as one run.
    windows = [out for _, out in truncated_windows(knet, seq, window=5)]
    assert_same(torch.cat(windows, 1), reference, atol=1e-6)
    # Without covariances (training): the same states, residuals and gains. On the torch path,
    # as the reference (the training kernel's own equality is in test_native.py).
    knet.native = False
    lean = knet.run_sequence(seq, covariances=False)
    assert keys.POSTERIOR_COVARIANCE not in lean.keys(True)
    assert_same(lean, reference, [keys.POSTERIOR_STATE, keys.INNOVATION_RESIDUAL, keys.KALMANNET_GAIN, *HIDDEN], atol=1e-6)


@pytest.mark.parametrize("batch_shape", [(), (5,), (2, 3)], ids=["scalar", "flat", "nested"])
def test_any_batch_shape(batch_shape):
    torch.manual_seed(8)
    knet = KalmanNet(zero_initial_gain=False)
    n = math.prod(batch_shape)
    seq = random_sequence(batch=n, steps=4, n_points=2, seed=8)
    shaped = seq.reshape(*batch_shape, 4)
    out = rollout(knet, shaped)
    assert out.batch_size == torch.Size([*batch_shape, 4])
    flat = rollout(knet, seq)
    assert_same(out.reshape(n, 4), flat, atol=1e-6)
    assert not keys.spec_mismatches(knet.output_spec(batch_shape, 2), out[..., 1])


def test_float64_and_bad_inputs():
    seq64 = random_sequence(batch=2, steps=3, dtype=torch.float64)
    out = rollout(KalmanNet(zero_initial_gain=False).double(), seq64)
    assert out[keys.POSTERIOR_STATE].dtype == torch.float64
    with pytest.raises(ValueError, match=r"'measurement', 'z'.*float64"):
        rollout(KalmanNet(zero_initial_gain=False), seq64)
    seq = random_sequence(batch=2, steps=3)
    step = seq[:, 0].clone()
    step[keys.MEASUREMENT_R] = -step[keys.MEASUREMENT_R]
    with pytest.raises(ValueError, match="'measurement', 'R'"):
        KalmanNet(zero_initial_gain=False)(step)
    later = seq[:, 1].clone()
    with pytest.raises(ValueError, match=r"'posterior', 'state'.*missing"):
        KalmanNet(zero_initial_gain=False)(later)  # a continuing track without its state


def test_hidden_state_never_on_module_and_gradients_flow():
    knet = KalmanNet(zero_initial_gain=False)
    before = {k: v.clone() for k, v in knet.state_dict().items()}
    seq = random_sequence(batch=3, steps=6)
    out = knet.run_sequence(seq)
    loss = (out[keys.POSTERIOR_STATE] - seq[keys.TARGET_STATE])[..., :2].square().mean()
    loss.backward()
    assert all(torch.equal(before[k], v) for k, v in knet.state_dict().items())
    grads = [p.grad for p in knet.gain_network.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    torch.manual_seed(9)
    knet = KalmanNet(zero_initial_gain=False).double()
    seq = random_sequence(batch=3, steps=8, n_points=3, dtype=torch.float64)
    cpu = knet.run_sequence(seq)
    gpu = knet.cuda().run_sequence(seq.cuda())
    assert_same(gpu.cpu(), cpu, atol=1e-9)
    assert_same(rollout(knet, seq.cuda()).cpu(), cpu, atol=1e-9)


# --- training robustness ---------------------------------------------------------------


def test_guarded_step_skips_non_finite_loss_and_gradient():
    knet = KalmanNet(zero_initial_gain=False)
    optimiser = torch.optim.Adam(knet.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in knet.parameters()]
    seq = random_sequence(batch=2, steps=4)
    loss = knet.run_sequence(seq)[keys.POSTERIOR_STATE].sum() * math.nan
    report = guarded_step(loss, optimiser, knet.parameters(), max_norm=1.0)
    assert not report.stepped
    assert all(torch.equal(a, b) for a, b in zip(before, knet.parameters()))
    assert all(p.grad is None for p in knet.parameters())
    loss = knet.run_sequence(seq)[keys.POSTERIOR_STATE].square().sum() * 1e6
    report = guarded_step(loss, optimiser, knet.parameters(), max_norm=1.0)
    assert report.stepped and report.grad_norm > 1.0  # clipped, not skipped


# --- learning ----------------------------------------------------------------------------


def _position_mse_db(estimate, sequence) -> float:
    error = (estimate[..., :2] - sequence[keys.TARGET_STATE][..., :2]).square().sum(-1).mean()
    return 10 * math.log10(error.item())


FIXED_R = torch.diag(torch.tensor([0.3, 0.3, 0.2, 0.2]))


def _with_known_noise(sequence, seed: int):
    """The same truth, measured with one fixed, known ``R`` (KalmanNet does not see R)."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(sequence[keys.MEASUREMENT_Z].shape, generator=g) @ torch.linalg.cholesky(FIXED_R).mT
    sequence[keys.MEASUREMENT_Z] = sequence[keys.TARGET_STATE][..., None, :4] + noise
    sequence[keys.MEASUREMENT_R] = FIXED_R.expand_as(sequence[keys.MEASUREMENT_R]).clone()
    return sequence


@pytest.fixture
def one_thread():
    """Small per-step ops on shared cores: a second OpenMP thread that gets descheduled
    stalls every op at its barrier (measured: 10-100x slower under load), one never does."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("native", [True, False], ids=["kernel", "torch"])
def test_learns_to_within_1p5_db_of_the_optimal_kalman_filter(one_thread, native):
    """Seeded short training on linear CA data with known noise (~15-40 s on this machine
    on the torch path, a few on the training kernel).

    The truth is the KF's model (CA, acceleration-increment std 0.5, fixed R), so the KF is
    optimal. Measured: gap 0.4 dB after 75 Adam steps, 0.1-0.3 dB after 150-450; with the
    default per-point random R (which KalmanNet cannot see) the gap levels off near 1 dB.
    """
    from estimators.losses import distance_weighted_position_mse

    torch.manual_seed(0)
    data = dict(steps=40, n_points=1, missed_probability=0.05)
    held_out = _with_known_noise(random_sequence(batch=256, seed=10_000, **data), seed=10_001)
    kf = KalmanFilter(motion=ConstantAcceleration(noise_std=0.5), initial_acceleration_std=1.0)
    knet = KalmanNet(validate=False, native=native)
    with torch.no_grad():
        kf_db = _position_mse_db(rollout(kf, held_out)[keys.POSTERIOR_STATE], held_out)
        untrained_db = _position_mse_db(knet.run_sequence(held_out)[keys.POSTERIOR_STATE], held_out)
    optimiser = torch.optim.Adam(knet.parameters(), lr=1e-3)
    for iteration in range(100):
        batch = _with_known_noise(random_sequence(batch=32, seed=iteration, **data), seed=20_000 + iteration)
        out = knet.run_sequence(batch, covariances=False)
        loss = distance_weighted_position_mse(out[keys.POSTERIOR_STATE], batch[keys.TARGET_STATE], batch[keys.TARGET_RANGE])
        assert guarded_step(loss, optimiser, knet.parameters(), max_norm=1.0).stepped
    with torch.no_grad():
        trained_db = _position_mse_db(knet.run_sequence(held_out)[keys.POSTERIOR_STATE], held_out)
    print(f"KF {kf_db:.2f} dB, untrained {untrained_db:.2f} dB, trained {trained_db:.2f} dB, gap {trained_db - kf_db:.2f} dB")
    assert trained_db - kf_db < 1.5
    assert trained_db > kf_db - 0.1  # nobody beats the optimal filter (sanity of the comparison)
    assert untrained_db - trained_db > 10.0


def test_default_initial_gain_is_zero_so_the_untrained_filter_is_the_prediction():
    seq = random_sequence(batch=3, steps=6, n_points=2, seed=11)
    out = rollout(KalmanNet(), seq)
    assert (out[keys.KALMANNET_GAIN] == 0).all()
    # K = 0: the posterior is the prior, which is the motion model's prediction.
    torch.testing.assert_close(out[keys.POSTERIOR_STATE][:, 1:], out[keys.PRIOR_STATE][:, 1:])
    # ... and it still learns: the output layer gets a gradient.
    knet = KalmanNet()
    rollout(knet, seq)[keys.POSTERIOR_STATE].square().sum().backward()
    assert knet.gain_network.fc2[2].weight.grad.abs().sum() > 0
