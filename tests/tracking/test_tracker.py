"""The tracker's update and start are the filter's own; the scan loop tracks crossing targets
in clutter with missed detections, with stable ids."""

from __future__ import annotations

import math

import pytest
import torch

from estimators import IMM, KalmanFilter, KalmanNet, keys, rollout
from tests.tracking.test_gating import FILTERS, STATE_KEYS, _last_scan
from tracking import Tracker, gospa, predict_tracks, start_tracks, update_tracks


@pytest.mark.parametrize("make, data", FILTERS, ids=["kf", "imm", "ekf-radar", "ukf-radar", "imm-radar"])
def test_update_with_the_assignment_is_the_filters_step(make, data):
    estimator = make().double()
    sequence = data(batch=12, steps=8, n_points=1, dtype=torch.float64, seed=3)
    sequence[keys.MEASUREMENT_MASK][:, -1] = True  # every track has its detection in the last scan
    out = rollout(estimator, sequence)
    state, dt, z, R, context, *_ = _last_scan(estimator, sequence)
    prediction = predict_tracks(estimator, state, dt)
    assignment = torch.arange(12)
    assignment[[2, 7]] = -1  # two misses: their prior passes through
    updated = update_tracks(estimator, prediction, z, R, context, assignment)
    hit = assignment >= 0
    for key in (keys.POSTERIOR_STATE, keys.POSTERIOR_COVARIANCE):
        torch.testing.assert_close(updated[key][hit], out.get(key)[hit, -1], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(updated[keys.POSTERIOR_STATE][~hit], prediction["state"][~hit])
    torch.testing.assert_close(updated[keys.POSTERIOR_STATE][~hit], out.get(keys.PRIOR_STATE)[~hit, -1], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("make, data", FILTERS, ids=["kf", "imm", "ekf-radar", "ukf-radar", "imm-radar"])
def test_a_new_track_starts_as_the_filters_step_starts_one(make, data):
    estimator = make().double()
    sequence = data(batch=6, steps=2, n_points=1, dtype=torch.float64, seed=5)
    sequence[keys.MEASUREMENT_MASK][:] = True
    out = rollout(estimator, sequence)
    first = sequence[:, 0]
    context = {k: first.get(k)[:, 0] for k in estimator.measurement.context_keys}
    started = start_tracks(estimator, first.get(keys.MEASUREMENT_Z)[:, 0], first.get(keys.MEASUREMENT_R)[:, 0], context)
    for key in STATE_KEYS:
        if key in out.keys(True):
            torch.testing.assert_close(started[key], out.get(key)[:, 0], rtol=1e-12, atol=1e-12)


def _scenario(seed: int, scans: int = 60, dt: float = 0.1, detection_probability: float = 0.9, clutter: float = 5.0):
    """Eight targets on crossing straight and turning paths in a 200 m square, seen with
    probability P_D, with Poisson clutter uniform over the square; (x, y, vx, vy) detections."""
    generator = torch.Generator().manual_seed(seed)
    angle = torch.arange(8, dtype=torch.float64) * math.pi / 4
    centre = torch.tensor([100.0, 100.0], dtype=torch.float64)
    speed, turn = 10.0, torch.tensor([0.0, 0.0, 0.3, 0.0, -0.3, 0.0, 0.0, 0.2], dtype=torch.float64)
    position = centre + 60 * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    heading = angle + math.pi + 0.2  # towards the centre, crossing there
    noise_std = torch.tensor([0.7, 0.7, 0.5, 0.5], dtype=torch.float64)
    scans_out = []
    for scan in range(scans):
        heading = heading + turn * dt
        velocity = speed * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
        position = position + velocity * dt
        truth = torch.cat([position, velocity], -1)
        seen = torch.rand(8, generator=generator, dtype=torch.float64) < detection_probability
        own = truth[seen] + torch.randn(int(seen.sum()), 4, generator=generator, dtype=torch.float64) * noise_std
        n_clutter = int(torch.poisson(torch.tensor(clutter), generator=generator))
        false = torch.cat([torch.rand(n_clutter, 2, generator=generator, dtype=torch.float64) * 200,
                           torch.randn(n_clutter, 2, generator=generator, dtype=torch.float64) * 10], -1)
        z = torch.cat([own, false])
        scans_out.append((scan * dt, truth, z, torch.diag(noise_std**2).expand(len(z), 4, 4)))
    return scans_out


# The scenario's clutter density in (x, y, vx, vy): 5 points over 200 m x 200 m, velocities N(0, 10²) per axis.
CLUTTER_DENSITY = 5 / 200**2 / (2 * math.pi * 10**2)


@pytest.mark.parametrize("association", ["most_pairs", "least_distance", "jpda", "pda"])
@pytest.mark.parametrize("make", [KalmanFilter, IMM], ids=["kf", "imm"])
def test_crossing_targets_in_clutter_are_tracked_with_stable_ids(make, association):
    probabilistic = dict(detection_probability=0.9, clutter_density=CLUTTER_DENSITY) if "pda" in association else {}
    tracker = Tracker(make().double(), confirm_hits=3, confirm_window=5, max_misses=3, association=association,
                      **probabilistic)
    tracks, errors, count_right, ids_per_target = None, [], 0, [[] for _ in range(8)]
    no_tracks = gospa(torch.zeros(8, 2), torch.zeros(0, 2), c=10.0)["gospa"]
    for scan, (time, truth, z, R) in enumerate(_scenario(seed=0)):
        tracks = tracker.step(tracks, time, z, R)
        if scan < 10:  # confirmation takes 3 scans; the start's velocity is unknown
            continue
        confirmed = tracks.select(tracks.confirmed)
        errors.append(gospa(truth[:, :2], confirmed.position, c=10.0)["gospa"])
        count_right += len(confirmed) == 8
        distance = torch.cdist(truth[:, :2], confirmed.position)
        for target in range(8):
            if len(confirmed) and distance[target].min() < 3.0:
                ids_per_target[target].append(int(confirmed.ids[distance[target].argmin()]))
    mean_gospa = sum(errors) / len(errors)
    assert mean_gospa < 0.2 * no_tracks, (mean_gospa, no_tracks)  # 20 with no track at all
    assert count_right >= 0.9 * len(errors)
    for ids in ids_per_target:  # each target keeps one track through the crossing
        assert len(ids) >= 0.9 * len(errors)
        assert max(ids.count(i) for i in set(ids)) >= 0.9 * len(ids)


def test_bad_input_and_settings_are_named():
    kf = KalmanFilter()
    tracker = Tracker(kf)
    tracks = tracker.step(None, 1.0, torch.zeros(2, 4), torch.eye(4).expand(2, 4, 4))
    assert len(tracks) == 2 and tracks.ids.tolist() == [0, 1] and not tracks.confirmed.any()
    with pytest.raises(ValueError, match="before the last scan's 1.0 s"):
        tracker.step(tracks, 0.5, torch.zeros(1, 4), torch.eye(4)[None])
    with pytest.raises(ValueError, match=r"z must be \[M, 4\]"):
        tracker.step(None, 0.0, torch.zeros(1, 3), torch.eye(3)[None])
    empty = tracker.step(tracks, 1.1, torch.zeros(0, 4), torch.zeros(0, 4, 4))  # an empty scan: every track misses
    assert empty.misses.tolist() == [1, 1] and empty.ids.tolist() == [0, 1]
    with pytest.raises(TypeError, match="KalmanNet has no Gaussian prior"):
        Tracker(KalmanNet())
    with pytest.raises(ValueError, match="confirm_hits <= confirm_window"):
        Tracker(kf, confirm_hits=4, confirm_window=3)
    with pytest.raises(ValueError, match="'jpda' needs detection_probability and clutter_density"):
        Tracker(kf, association="jpda")
    with pytest.raises(ValueError, match="association must be one of"):
        Tracker(kf, association="nearest")


def test_stone_soup_logic_gives_stone_soups_tracks():
    """With Stone Soup's logic (confirmed at the M-th update, confirmed tracks first, least
    total Mahalanobis distance), the confirmed tracks equal Stone Soup's, scan by scan."""
    pytest.importorskip("stonesoup")
    from estimators import ConstantVelocity
    from tests.tracking.stonesoup_mirror import positions, stone_soup_tracker

    scans = _scenario(seed=1, scans=30)
    settings = dict(gate_probability=0.99, confirm_hits=3, max_misses=3, tentative_misses=2)
    ours = Tracker(KalmanFilter(ConstantVelocity(2.0), initial_acceleration_std=3.0).double(), confirm_window=None,
                   confirmed_first=True, association="least_distance", **settings)
    theirs = stone_soup_tracker(ConstantVelocity(2.0), [(t, z, R) for t, _, z, R in scans],
                                initial_acceleration_std=3.0, **settings)
    tracks, compared = None, 0
    for time, truth, z, R in scans:
        tracks = ours.step(tracks, time, z, R)
        _, their_tracks = next(theirs)
        mine = tracks.select(tracks.confirmed).position
        assert len(mine) == len(their_tracks)
        assert gospa(mine, positions(their_tracks), c=10.0)["gospa"] < 1e-6
        compared += len(mine)
    assert compared > 100  # the scans had confirmed tracks to compare


def test_several_sensors_feed_one_state_each_in_its_own_model():
    """A target seen in turn by a camera (position only) and a radar (range, azimuth, range
    rate): one track, confirmed, on the truth; the filter given keeps its own model."""
    from estimators import ConstantVelocity
    from estimators.measurements import Position, RadarDetection

    kf = KalmanFilter(ConstantVelocity(1.0)).double()
    tracker = Tracker(kf, sensors={"camera": Position(), "radar": RadarDetection()})
    generator = torch.Generator().manual_seed(0)
    tracks, pose = None, torch.zeros(1, 3, dtype=torch.float64)
    for scan in range(40):
        time = 0.1 * scan
        truth = torch.tensor([20.0 + 5.0 * time, 10.0 - 2.0 * time, 5.0, -2.0], dtype=torch.float64)
        if scan % 2 == 0:
            z = truth[None, :2] + 0.3 * torch.randn(1, 2, generator=generator, dtype=torch.float64)
            tracks = tracker.step(tracks, time, z, torch.eye(2, dtype=torch.float64)[None] * 0.09, sensor="camera")
        else:
            clean = RadarDetection().h(torch.cat([truth, torch.zeros(2, dtype=torch.float64)])[None], {RadarDetection.context_keys[0]: pose})
            noise_std = torch.tensor([0.2, 0.005, 0.1], dtype=torch.float64)
            z = clean + noise_std * torch.randn(1, 3, generator=generator, dtype=torch.float64)
            tracks = tracker.step(tracks, time, z, torch.diag(noise_std**2)[None], {RadarDetection.context_keys[0]: pose},
                                  sensor="radar")
    assert tracks.ids.tolist() == [0] and bool(tracks.confirmed[0])
    error = tracks.state[keys.POSTERIOR_STATE][0, :4] - truth
    assert float(error[:2].norm()) < 0.5 and float(error[2:].norm()) < 1.0
    assert type(kf.measurement).__name__ == "PositionVelocity"  # the views did not change it
    with pytest.raises(ValueError, match=r"sensor 'lidar' is not one of the tracker's sensors \['camera', 'radar'\]"):
        tracker.step(tracks, 4.0, torch.zeros(1, 2), torch.eye(2)[None], sensor="lidar")


def _same_tracks(got, expected):
    assert got.ids.tolist() == expected.ids.tolist() and got.next_id == expected.next_id and got.time == expected.time
    for name in ("hits", "updates", "misses", "age", "confirmed"):
        assert torch.equal(getattr(got, name), getattr(expected, name)), name
    for key in expected.state:
        torch.testing.assert_close(got.state[key], expected.state[key], rtol=0, atol=0, equal_nan=True, msg=str(key))


@pytest.mark.parametrize("association", ["most_pairs", "jpda"])
def test_a_late_scan_within_the_lag_gives_the_tracks_of_scans_in_order(association):
    """Scans delivered late (two, three and five scans behind, one of them from another
    sensor) are processed in their place in time: the tracks equal those of the same scans in
    time order, exactly, ids and management included."""
    from estimators import ConstantVelocity
    from estimators.measurements import PositionVelocity

    probabilistic = dict(detection_probability=0.9, clutter_density=CLUTTER_DENSITY) if association == "jpda" else {}
    kf = KalmanFilter(ConstantVelocity(1.0)).double()
    settings = dict(association=association, sensors={"a": PositionVelocity(), "b": PositionVelocity()}, **probabilistic)
    scans = [(time, z, R, "a" if i % 3 else "b") for i, (time, _, z, R) in enumerate(_scenario(seed=1, scans=30))]
    in_order, late = Tracker(kf, **settings), Tracker(kf, out_of_sequence_lag=0.55, **settings)
    expected = None
    for time, z, R, sensor in scans:
        expected = in_order.step(expected, time, z, R, sensor=sensor)
    delivery = list(range(30))
    for position, delay in ((8, 2), (15, 3), (25, 5)):  # scan `position` arrives after `delay` later ones
        delivery.remove(position)
        delivery.insert(position + delay, position)
    tracks = None
    for index in delivery:
        time, z, R, sensor = scans[index]
        tracks = late.step(tracks, time, z, R, sensor=sensor)
    _same_tracks(tracks, expected)
    assert all(s.time >= tracks.time - 0.55 for s in tracks.history) and len(tracks.history) == 6


def test_a_scan_older_than_the_lag_or_without_it_is_refused():
    kf = KalmanFilter()
    scans = [(0.1 * i, torch.full((1, 4), float(i)), torch.eye(4)[None]) for i in range(6)]
    for lag, late_time, message in ((None, 0.35, r"set Tracker\(out_of_sequence_lag=seconds\)"),
                                    (0.2, 0.25, "0.25 s before the last scan's 0.5 s, more than the out_of_sequence_lag of 0.2 s")):
        tracker, tracks = Tracker(kf, out_of_sequence_lag=lag), None
        for time, z, R in scans:
            tracks = tracker.step(tracks, time, z, R)
        with pytest.raises(ValueError, match=message):
            tracker.step(tracks, late_time, torch.zeros(1, 4), torch.eye(4)[None])
    for bad in (-1.0, True, float("inf")):
        with pytest.raises(ValueError, match="out_of_sequence_lag must be None or a finite number of seconds >= 0"):
            Tracker(kf, out_of_sequence_lag=bad)
    without = None
    for time, z, R in scans:
        without = Tracker(kf).step(without, time, z, R)
    with pytest.raises(ValueError, match="carry no history of recent scans"):
        Tracker(kf, out_of_sequence_lag=1.0).step(without, 0.35, torch.zeros(1, 4), torch.eye(4)[None])
