"""The visible-face measurement model: its geometry, its Jacobian, a correctly specified filter
on it, and the bias it removes on data scattered by a law of this test's own."""

import math

import pytest
import torch

from estimators import ConstantAcceleration, KalmanFilter, PositionVelocity, VisibleFace, keys, rollout
from estimators.testing import random_sequence

SENSOR = keys.MEASUREMENT_SENSOR_POSE
SENSOR_AT = (-120.0, -80.0)  # far enough that no track passes through the radar
f64 = torch.float64


def _h(model, state, sensor=(0.0, 0.0, 0.0)):
    pose = torch.tensor(sensor, dtype=f64).expand(*state.shape[:-1], 3)
    return model.h(state, {SENSOR: pose})


@pytest.mark.parametrize("heading, expected", [
    (0.0, 2.0),                  # seen from behind: half the length nearer
    (math.pi, 2.0),              # coming towards the sensor: the front face, half the length
    (math.pi / 2, 1.0),          # crossing: the side, half the width
], ids=["behind", "front", "side"])
def test_the_visible_point_is_half_a_face_nearer_along_the_line_of_sight(heading, expected):
    model = VisibleFace(length=4.0, width=2.0, heading_speed=1e-3)  # no blend at 15 m/s
    state = torch.tensor([[30.0, 0.0, 15 * math.cos(heading), 15 * math.sin(heading), 0.0, 0.0]], dtype=f64)
    offset = _h(model, state)[0, :2] - state[0, :2]
    torch.testing.assert_close(offset, torch.tensor([-expected, 0.0], dtype=f64), rtol=0, atol=1e-7)  # blend: (1e-3 / 15)²
    torch.testing.assert_close(_h(model, state)[0, 2:], state[0, 2:4])  # velocity observed as it is


def test_the_offset_lies_on_the_line_of_sight_and_at_rest_is_the_mean_over_headings():
    model = VisibleFace(length=4.5, width=1.8)
    g = torch.Generator().manual_seed(1)
    state = torch.cat([torch.randn(200, 2, generator=g, dtype=f64) * 40, torch.randn(200, 2, generator=g, dtype=f64) * 8,
                       torch.zeros(200, 2, dtype=f64)], -1)
    sensor = (3.0, -2.0, 0.4)
    offset = _h(model, state, sensor)[:, :2] - state[:, :2]
    line = state[:, :2] - torch.tensor(sensor[:2], dtype=f64)
    cross = offset[:, 0] * line[:, 1] - offset[:, 1] * line[:, 0]
    assert cross.abs().max() < 1e-9  # no tangential bias
    assert ((offset * line).sum(-1) < 0).all()  # towards the sensor
    # Between L W / (2 |(L, W)|) (seen along the box's diagonal) and L / 2 (end-on).
    assert offset.norm(dim=-1).min() >= 4.5 * 1.8 / (2 * math.hypot(4.5, 1.8)) - 1e-9
    assert offset.norm(dim=-1).max() <= 2.25 + 1e-9
    rest = state.clone()
    rest[:, 2:4] = 0.0
    expected = math.pi * 4.5 * 1.8 / (4 * (4.5 + 1.8))  # L W / 2 over the mean denominator 2 (W + L) / π
    torch.testing.assert_close((_h(model, rest, sensor)[:, :2] - rest[:, :2]).norm(dim=-1),
                               torch.full((200,), expected, dtype=f64))


def test_jacobian_equals_autograd_moving_slow_and_at_rest():
    model = VisibleFace(length=4.5, width=1.8, heading_speed=0.5)
    g = torch.Generator().manual_seed(0)
    states = torch.randn(40, 6, generator=g, dtype=f64) * torch.tensor([30, 30, 6, 6, 1, 1], dtype=f64)
    states[::7, 2:4] *= 0.05  # below heading_speed: the blend's own derivative
    states[3, 2:4] = 0.0      # at rest
    poses = torch.randn(40, 3, generator=g, dtype=f64)
    for state, pose in zip(states, poses):
        expected = torch.autograd.functional.jacobian(lambda s: model.h(s, {SENSOR: pose}), state)
        torch.testing.assert_close(model.jacobian(state, {SENSOR: pose}), expected, rtol=1e-9, atol=1e-11)
    batched = model.jacobian(states, {SENSOR: poses})
    assert batched.shape == (40, 4, 6)


@pytest.mark.parametrize("bad", [dict(length=0.0), dict(width=-1.0), dict(length=float("nan")), dict(heading_speed=0.0)],
                         ids=["zero-length", "negative-width", "nan-length", "zero-speed"])
def test_an_extent_that_is_not_positive_is_named(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=rf"VisibleFace: {name} must be a positive number"):
        VisibleFace(**bad)


def _sequence(batch, steps, seed, sensor=SENSOR_AT):
    """Point-target tracks at road speeds, seen from a fixed radar; z to be replaced. The truth
    is random_sequence's constant-acceleration motion plus a constant velocity of 8-14 m/s
    (a CA trajectory still, with the same process noise), so the heading is well defined."""
    seq = random_sequence(batch=batch, steps=steps, n_points=1, dtype=f64, seed=seed, missed_probability=0.0)
    g = torch.Generator().manual_seed(seed)
    heading = torch.rand(batch, 1, generator=g, dtype=f64) * 2 * math.pi
    velocity = (8 + 6 * torch.rand(batch, 1, generator=g, dtype=f64)) * torch.cat([heading.cos(), heading.sin()], -1)
    elapsed = torch.cumsum(torch.where(seq[keys.IS_INIT][..., 0], 0.0, seq[keys.DT]), -1)[..., None]
    truth = seq[keys.TARGET_STATE].clone()
    truth[..., :2] += velocity[:, None] * elapsed
    truth[..., 2:4] += velocity[:, None]
    seq[keys.TARGET_STATE] = truth
    seq[SENSOR] = torch.tensor([*sensor, 0.0], dtype=f64).expand(batch, steps, 1, 3).clone()
    return seq, g


def _filter(measurement=None):
    # The truth's process noise and initial acceleration spread (random_sequence's).
    return KalmanFilter(ConstantAcceleration(0.5), measurement, initial_acceleration_std=1.0).double()


def _nees(out, seq):
    error = (seq[keys.TARGET_STATE] - out[keys.POSTERIOR_STATE])[..., :4]
    P = out[keys.POSTERIOR_COVARIANCE][..., :4, :4]
    return (error[..., None, :] @ torch.linalg.solve(P, error[..., None]))[..., 0, 0]


def test_a_correctly_specified_filter_is_consistent_on_visible_face_data():
    """Measurements drawn from the model itself plus their R: the EKF's NEES (4 dof) is about 4
    (and a centre-point filter fed the same data is not: the check can fail)."""
    model = VisibleFace(length=4.5, width=1.8)
    seq, g = _sequence(600, 40, seed=3)
    truth = seq[keys.TARGET_STATE]
    R = seq[keys.MEASUREMENT_R]
    noise = (torch.linalg.cholesky(R) @ torch.randn(*R.shape[:-1], 1, generator=g, dtype=f64))[..., 0]
    seq[keys.MEASUREMENT_Z] = model.h(truth[..., None, :], {SENSOR: seq[SENSOR]}) + noise
    nees = _nees(rollout(_filter(model), seq), seq)[:, 10:]
    assert 3.6 <= nees.mean().item() <= 4.4, nees.mean().item()
    centre = _nees(rollout(_filter(), seq.exclude(SENSOR)), seq)[:, 10:]
    assert centre.mean().item() > 2 * nees.mean().item()


def _box_scatter(truth, sensor, g, length, width, points=6):
    """This test's own scattering law (not the model's, not the simulator's): detections
    uniform along the faces the radar sees, a face chosen with probability proportional to its
    length times the squared cosine between its normal and the line of sight (specular: a face
    turned to the radar returns more than its projection says); one in ten a wheel (the
    visible side's axles, a fifth of the length from each end), one in twenty an interior
    point; the fused point their mean, plus 0.2 m of sensor noise. ``length``, ``width``: each
    track's own, ``[B, 1]``."""
    batch, steps = truth.shape[:2]
    heading = torch.atan2(truth[..., 3], truth[..., 2])
    e = torch.stack([heading.cos(), heading.sin()], -1)  # [B, T, 2]
    n = torch.stack([-heading.sin(), heading.cos()], -1)
    centre, to_sensor = truth[..., :2], torch.tensor(sensor, dtype=f64) - truth[..., :2]
    L, W = length.expand(batch, steps)[..., None], width.expand(batch, steps)[..., None]  # [B, T, 1]
    # Per face: outward normal, midpoint offset, direction along it, half its length (front, rear, left, right).
    normals = torch.stack([e, -e, n, -n], -2)  # [B, T, 4, 2]
    mids = torch.stack([e * L / 2, -e * L / 2, n * W / 2, -n * W / 2], -2)
    directions = torch.stack([n, n, e, e], -2)
    halves = torch.cat([W / 2, W / 2, L / 2, L / 2], -1)  # [B, T, 4]
    facing = (normals * to_sensor[..., None, :]).sum(-1) / to_sensor.norm(dim=-1, keepdim=True)  # cos(normal, line of sight)
    visible = (normals * (to_sensor[..., None, :] - mids)).sum(-1) > 0
    weights = (2 * halves * facing.square() * visible).reshape(-1, 4)
    side = torch.where((n * to_sensor).sum(-1, keepdim=True) > 0, n, -n) * W / 2  # the side the radar sees
    total = torch.zeros(batch, steps, 2, dtype=f64)
    for _ in range(points):
        pick = torch.multinomial(weights, 1, generator=g).reshape(batch, steps, 1)
        take = lambda x: x.gather(-2, pick[..., None].expand(-1, -1, 1, 2))[..., 0, :]  # noqa: E731
        along = 2 * torch.rand(batch, steps, 1, generator=g, dtype=f64) - 1
        point = centre + take(mids) + along * halves.gather(-1, pick) * take(directions)
        inside = centre + (torch.rand(batch, steps, 1, generator=g, dtype=f64) - 0.5) * L * e \
            + (torch.rand(batch, steps, 1, generator=g, dtype=f64) - 0.5) * W * n
        axle = torch.where(torch.rand(batch, steps, 1, generator=g) < 0.5, 0.3, -0.3) * L * e
        kind = torch.rand(batch, steps, 1, generator=g, dtype=f64)
        total += torch.where(kind < 0.05, inside, torch.where(kind < 0.15, centre + side + axle, point))
    return total / points + 0.2 * torch.randn(batch, steps, 2, generator=g, dtype=f64)


def test_the_visible_face_model_removes_most_of_the_bias_of_another_scattering_law():
    """Objects within 10% of the nominal size, scattered by this test's own law: the filter with the
    visible-face model (nominal size) has at most 30% of the centre-point filter's bias."""
    sensor = SENSOR_AT
    seq, g = _sequence(400, 40, seed=5, sensor=sensor)
    truth = seq[keys.TARGET_STATE]
    scale = 0.9 + 0.2 * torch.rand(400, 1, generator=g, dtype=f64)  # each object's own size, around the nominal
    z = truth[..., None, :4].clone()
    z[..., 0, :2] = _box_scatter(truth, sensor, g, 4.5 * scale, 1.8 * scale)
    z[..., 0, 2:] = truth[..., 2:4] + 0.3 * torch.randn(*truth.shape[:2], 2, generator=g, dtype=f64)
    seq[keys.MEASUREMENT_Z] = z
    R = torch.diag(torch.tensor([0.5, 0.5, 0.1, 0.1], dtype=f64))
    seq[keys.MEASUREMENT_R] = R.expand_as(seq[keys.MEASUREMENT_R]).clone()

    def bias(estimator, data):
        error = rollout(estimator.double(), data)[keys.POSTERIOR_STATE][:, 10:, :2] - truth[:, 10:, :2]
        line = truth[:, 10:, :2] - torch.tensor(sensor, dtype=f64)
        return (error * line / line.norm(dim=-1, keepdim=True)).sum(-1).mean().abs().item()  # along the line of sight

    centre = bias(_filter(PositionVelocity()), seq.exclude(SENSOR))
    face = bias(_filter(VisibleFace(4.5, 1.8)), seq)
    assert centre > 0.5, centre  # the case is real: most of a metre towards the radar
    print(f"bias along the line of sight: centre-point {centre:.3f} m, visible face {face:.3f} m")
    assert face <= 0.3 * centre, (face, centre)


def test_the_step_nis_of_a_visible_face_filter_is_taken_against_its_h():
    """On data drawn from the model, the metrics' per-step NIS (told the model) is about its 4
    dof; taken against the centre (H = [I 0], the default) it is not."""
    from estimators.metrics import EstimationMetrics

    model = VisibleFace(length=4.5, width=1.8)
    seq, g = _sequence(600, 40, seed=4)
    R = seq[keys.MEASUREMENT_R]
    noise = (torch.linalg.cholesky(R) @ torch.randn(*R.shape[:-1], 1, generator=g, dtype=f64))[..., 0]
    seq[keys.MEASUREMENT_Z] = model.h(seq[keys.TARGET_STATE][..., None, :], {SENSOR: seq[SENSOR]}) + noise
    out = rollout(_filter(model), seq).update(seq)
    told, default = EstimationMetrics(measurement=model), EstimationMetrics()
    told.update(out[:, 10:])
    default.update(out[:, 10:])
    assert 3.6 <= told.compute()["nis_mean"] <= 4.4, told.compute()["nis_mean"]
    assert default.compute()["nis_mean"] > 2 * told.compute()["nis_mean"]


def test_the_detection_model_is_the_radar_seen_at_the_visible_point_with_the_chain_rule_jacobian():
    from estimators import RadarDetection, VisibleFaceDetection

    model, face, radar = VisibleFaceDetection(4.5, 1.8), VisibleFace(4.5, 1.8), RadarDetection()
    g = torch.Generator().manual_seed(2)
    states = torch.randn(40, 6, generator=g, dtype=f64) * torch.tensor([30, 30, 6, 6, 1, 1], dtype=f64)
    states[::7, 2:4] *= 0.05  # below heading_speed
    states[3, 2:4] = 0.0      # at rest
    poses = torch.randn(40, 3, generator=g, dtype=f64)
    context = {SENSOR: poses}
    reflection = torch.cat([face.h(states, context), states[:, 4:]], -1)
    torch.testing.assert_close(model.h(states, context), radar.h(reflection, context), rtol=0, atol=1e-12)
    for state, pose in zip(states, poses):
        expected = torch.autograd.functional.jacobian(lambda s: model.h(s, {SENSOR: pose}), state)
        torch.testing.assert_close(model.jacobian(state, {SENSOR: pose}), expected, rtol=1e-9, atol=1e-11)
    # A track starts at the centre behind the detection: h of the start is the detection again.
    z = model.h(states, context)
    start, _ = model.initial_state(z, torch.eye(3, dtype=f64).expand(40, 3, 3) * 1e-4, context)
    moving = states[:, 2:4].norm(dim=-1) > 1.0
    start_state = torch.cat([start, torch.zeros(40, 2, dtype=f64)], -1)
    # Its velocity is the radial part of the truth's (the tangential one is unobserved), so the
    # heading, and with it the offset, is approximate: within a few decimetres of the detection.
    assert (model.h(start_state, context)[moving, 0] - z[moving, 0]).abs().max() < 0.6


def test_on_visible_face_detections_the_ukf_is_consistent_on_most_tracks_and_removes_the_bias():
    """Raw detections drawn from the model plus their R, cars at 8-14 m/s driving away from
    the sensors: the UKF's median NEES (4 dof) is about 4 and its position error well below the
    centre-point radar model's; the EKF (linearised at the start's unknown heading) is far off.
    Not every track settles: the range rate leaves the heading ambiguous at the start, and
    about a fifth of the tracks keep a NEES above 20 (the docstring of the model says so)."""
    from estimators import RadarDetection, UnscentedKalmanFilter, VisibleFaceDetection
    from estimators.testing import random_radar_sequence

    model = VisibleFaceDetection(4.5, 1.8)
    seq = random_radar_sequence(batch=400, steps=40, n_points=2, dtype=f64, seed=4, missed_probability=0.0,
                                distance_range=(25.0, 60.0))
    g = torch.Generator().manual_seed(4)
    truth = seq[keys.TARGET_STATE].clone()
    start = truth[:, 0, :2]
    heading = torch.atan2(start[:, 1], start[:, 0]) + (2 * torch.rand(400, generator=g, dtype=f64) - 1)  # away, ±1 rad
    velocity = (8 + 6 * torch.rand(400, 1, generator=g, dtype=f64)) * torch.stack([heading.cos(), heading.sin()], -1)
    elapsed = torch.cumsum(torch.where(seq[keys.IS_INIT][..., 0], 0.0, seq[keys.DT]), -1)[..., None]
    truth[..., :2] += velocity[:, None] * elapsed
    truth[..., 2:4] += velocity[:, None]
    seq[keys.TARGET_STATE] = truth
    R = seq[keys.MEASUREMENT_R]
    noise = (torch.linalg.cholesky(R) @ torch.randn(*R.shape[:-1], 1, generator=g, dtype=f64))[..., 0]
    clean = model.h(truth[..., None, :].expand(*R.shape[:-2], 6), {SENSOR: seq[SENSOR]})
    seq[keys.MEASUREMENT_Z] = model.residual(clean + noise, torch.zeros_like(clean))

    def run(filter_class, measurement):
        out = rollout(filter_class(ConstantAcceleration(0.5), measurement, initial_acceleration_std=1.0).double(), seq)
        nees = _nees(out, seq)[:, 10:]
        error = (out[keys.POSTERIOR_STATE] - truth)[:, 10:, :2].norm(dim=-1).mean().item()
        print(f"{filter_class.__name__} {type(measurement).__name__}: NEES median {nees.median():.2f}, "
              f"tracks above 20 {(nees.mean(1) > 20).double().mean():.2f}, position error {error:.2f} m")
        return nees.median().item(), error

    nees, error = run(UnscentedKalmanFilter, model)
    assert 3.5 <= nees <= 6.5, nees
    centre_nees, centre_error = run(UnscentedKalmanFilter, RadarDetection())
    assert centre_nees > 20 * nees and error < 0.7 * centre_error, (centre_nees, error, centre_error)
    ekf_nees, _ = run(KalmanFilter, model)
    assert ekf_nees > 20 * nees
