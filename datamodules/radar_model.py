"""The simulated radar: scan timing, detections on extended objects, clutter, noise.

All functions are vectorised over scans, object-scan pairs and points; randomness comes
from the ``numpy.random.Generator`` passed in.

Example:
    >>> import numpy as np
    >>> model = RadarModel()
    >>> ts, sensor = scan_schedule(np.random.default_rng(0), 0, 1_000_000, model)
    >>> 40 <= len(ts) <= 60 and set(sensor.tolist()) == {1, 2, 3, 4}
    True
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from datamodules import geometry
from datamodules.layout import DEFAULT_MOUNTINGS, Label, RadarNoise

_MOUNT = np.array([DEFAULT_MOUNTINGS[k] for k in sorted(DEFAULT_MOUNTINGS)])  # row = sensor_id - 1


@dataclass(frozen=True)
class RadarModel:
    """Parameters of the four simulated radars (recorded in ``simulation.json``).

    Detection count per scan on an object at range r: ``1 + Poisson(lambda - 1)`` with
    ``lambda = 12 (r/2)^-0.434 exp(-max(r - 40, 0)/40)`` times a size factor
    ``sqrt(L W / (4.5 * 1.8))`` (clipped to [0.15, 2.5]): ~12 at 2 m, ~5 at 15 m, ~3.5 at
    35 m, ~1.7 at 60 m for a car. The object is detected at all in a scan with
    probability ``pd = 0.97 - 0.17 (r/100)^2`` (0.8 times that for pedestrians/cyclists).
    Where on the object a detection lies (the scattering law; no estimator reads it): a face
    the sensor sees is picked with probability proportional to its length projected across the
    line of sight; on it, the point is a specular return at the face's point nearest the sensor
    (``specular_fraction``, spread ``N(0, 0.1 m)`` along the face), a corner return at one of its
    ends (``corner_fraction``, ``N(0, corner_spread)`` along it), or else uniform along it; every
    face point sits ``|N(0, depth_std)|`` inside the face (bumpers, mirrors, panel gaps). An
    ``interior_fraction`` of detections comes from anywhere under the body (underbody
    multipath). A detection within 0.35 m of an axle on a side of the body is a wheel: it gets a
    micro-Doppler velocity ``U(-1, 1) * speed`` along the heading.
    """

    scan_rate_hz: float = 13.5
    scan_rate_spread: float = 0.002  # relative spread of each sensor's actual rate
    jitter_std_us: float = 300.0
    drop_probability: float = 0.02
    ghost_fraction: float = 0.08  # share of clutter with a non-zero (multipath) Doppler
    ghost_doppler_std: float = 4.0
    wheel_half_window: float = 0.35
    specular_fraction: float = 0.25
    corner_fraction: float = 0.2
    corner_spread: float = 0.25
    depth_std: float = 0.2
    interior_fraction: float = 0.05
    noise: RadarNoise = field(default_factory=RadarNoise)

    def expected_detections(self, range_, size_factor):
        r = np.maximum(range_, 2.0)
        return 12.0 * (r / 2.0) ** -0.434 * np.exp(-np.maximum(r - 40.0, 0.0) / 40.0) * size_factor

    def detection_probability(self, range_, vulnerable):
        pd = 0.97 - 0.17 * np.clip(range_ / self.noise.max_range, 0.0, 1.0) ** 2
        return np.where(vulnerable, 0.8 * pd, pd)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["noise"] = self.noise.to_dict()
        out["count_model"] = "1 + Poisson(12 (r/2)^-0.434 exp(-max(r-40,0)/40) sqrt(LW/8.1) - 1)"
        out["detection_probability_model"] = "0.97 - 0.17 (r/100)^2; x0.8 for pedestrians and cyclists"
        out["scattering_model"] = ("visible face by projected length; specular at the nearest face point, corner, or uniform "
                                   "along it; |N(0, depth_std)| inside the face; interior_fraction under the body; wheels")
        return out


def scan_schedule(rng: np.random.Generator, t_start: int, t_end: int, model: RadarModel):
    """Scan timestamps (us, strictly increasing) and sensor ids of four unsynchronised radars."""
    times, sensors = [], []
    for sensor_id in sorted(DEFAULT_MOUNTINGS):
        period = 1e6 / model.scan_rate_hz * (1.0 + rng.normal(0.0, model.scan_rate_spread))
        n = int((t_end - t_start) / period) + 1
        t = t_start + rng.uniform(0.0, period) + np.arange(n) * period + rng.normal(0.0, model.jitter_std_us, n)
        keep = (t >= t_start) & (t < t_end) & (rng.random(n) >= model.drop_probability)
        times.append(np.round(t[keep]).astype(np.int64))
        sensors.append(np.full(keep.sum(), sensor_id, dtype=np.int8))
    times, sensors = np.concatenate(times), np.concatenate(sensors)
    order = np.argsort(times, kind="stable")
    times, sensors = times[order], sensors[order]
    # Scenes are keyed by timestamp: make equal ones distinct by 1 us steps.
    rank = np.arange(len(times))
    times = np.maximum.accumulate(times - rank) + rank
    return times, sensors


@dataclass
class EgoAtScan:
    """Per-item ego pose and velocity (items: scans, pairs or points)."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray

    def take(self, index) -> "EgoAtScan":
        return EgoAtScan(self.x[index], self.y[index], self.yaw[index], self.speed[index], self.yaw_rate[index])


def measure(rng, sensor_id, ego: EgoAtScan, true_range, true_azimuth, true_vr_compensated, noise: RadarNoise):
    """Add polar noise to true detections and derive every radar_data column.

    Returns a dict with range_sc, azimuth_sc, vr, vr_compensated, x_cc, y_cc, x_seq,
    y_seq; positions follow from the *measured* range and azimuth, and
    ``vr = vr_compensated - v_sensor . (cos phi, sin phi)`` with the measured angle, so
    the file satisfies the compensation formula exactly.
    """
    mount = _MOUNT[sensor_id.astype(np.int64) - 1]
    n = len(true_range)
    range_sc = np.maximum(true_range + rng.normal(0.0, noise.range_std, n), 0.1)
    azimuth_sc = true_azimuth + rng.normal(0.0, 1.0, n) * noise.azimuth_std(true_azimuth)
    vr_comp = true_vr_compensated + rng.normal(0.0, noise.doppler_std, n)
    svx, svy = geometry.sensor_velocity(ego.speed, ego.yaw_rate, mount[:, 0], mount[:, 1])
    phi = azimuth_sc + mount[:, 2]
    vr = vr_comp - (svx * np.cos(phi) + svy * np.sin(phi))
    x_cc, y_cc = geometry.sensor_to_car(range_sc, azimuth_sc, mount[:, 0], mount[:, 1], mount[:, 2])
    x_seq, y_seq = geometry.car_to_sequence(x_cc, y_cc, ego.x, ego.y, ego.yaw)
    return {"range_sc": range_sc, "azimuth_sc": azimuth_sc, "vr": vr, "vr_compensated": vr_comp,
            "x_cc": x_cc, "y_cc": y_cc, "x_seq": x_seq, "y_seq": y_seq}


@dataclass
class ObjectsAtScan:
    """Object-scan pairs: each object's true state at one scan, in the sequence frame."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray
    length: np.ndarray
    width: np.ndarray
    label: np.ndarray


_VULNERABLE = (Label.PEDESTRIAN, Label.PEDESTRIAN_GROUP, Label.BICYCLE, Label.MOTORIZED_TWO_WHEELER)
_WHEELED = (Label.CAR, Label.LARGE_VEHICLE, Label.TRUCK, Label.BUS, Label.BICYCLE, Label.MOTORIZED_TWO_WHEELER)


def _face_points(rng, edge, half_l, half_w, sensor_x, sensor_y, model: RadarModel):
    """Body-frame points of detections on ``edge`` (0 front, 1 rear, 2 left, 3 right) by the
    scattering law of :class:`RadarModel`; ``sensor_x``, ``sensor_y``: the sensor in the body frame."""
    n = len(edge)
    along_x = edge >= 2  # left and right faces run along the body's x axis
    half_along = np.where(along_x, half_l, half_w)
    half_across = np.where(along_x, half_w, half_l)
    kind = rng.random(n)
    specular = kind < model.specular_fraction
    corner = ~specular & (kind < model.specular_fraction + model.corner_fraction)
    nearest = np.clip(np.where(along_x, sensor_x, sensor_y), -half_along, half_along)
    end = np.where(rng.random(n) < 0.5, -half_along, half_along)
    along = np.select([specular, corner], [nearest + rng.normal(0.0, 0.1, n), end + rng.normal(0.0, model.corner_spread, n)],
                      default=rng.uniform(-1.0, 1.0, n) * half_along)
    along = np.clip(along, -half_along, half_along)
    outward = np.where((edge == 0) | (edge == 2), 1.0, -1.0)
    across = outward * np.maximum(half_across - np.abs(rng.normal(0.0, model.depth_std, n)), 0.0)
    bx, by = np.where(along_x, along, across), np.where(along_x, across, along)
    interior = rng.random(n) < model.interior_fraction
    bx = np.where(interior, rng.uniform(-1.0, 1.0, n) * half_l, bx)
    by = np.where(interior, rng.uniform(-1.0, 1.0, n) * half_w, by)
    return bx, by


def object_detections(rng, sensor_id, ego: EgoAtScan, obj: ObjectsAtScan, model: RadarModel):
    """Sample detections on the visible contour of each object-scan pair.

    Args:
        sensor_id: per pair, the scanning sensor (1..4).
        ego: per pair, the ego pose and velocity of the scan.
        obj: per pair, the object's state.

    Returns:
        ``(pair_index, columns)``: the pair each detection belongs to and the measured
        radar_data columns (see :func:`measure`) plus ``true_x_seq``/``true_y_seq``.
    """
    noise = model.noise
    mount = _MOUNT[sensor_id.astype(np.int64) - 1]
    # Object centre and heading in the car frame, then relative to the sensor.
    cx, cy = geometry.sequence_to_car(obj.x, obj.y, ego.x, ego.y, ego.yaw)
    heading = obj.yaw - ego.yaw
    dx, dy = cx - mount[:, 0], cy - mount[:, 1]
    centre_range = np.hypot(dx, dy)
    centre_az = geometry.wrap_angle(np.arctan2(dy, dx) - mount[:, 2])
    reach = np.hypot(obj.length, obj.width) / 2
    in_view = (centre_range - reach <= noise.max_range) & (centre_range > reach + 0.3) & (
        np.abs(centre_az) <= noise.fov_half + np.arctan2(reach, np.maximum(centre_range, 1e-3)))
    vulnerable = np.isin(obj.label, _VULNERABLE)
    detected = in_view & (rng.random(len(cx)) < model.detection_probability(centre_range, vulnerable))
    size = np.clip(np.sqrt(obj.length * obj.width / (4.5 * 1.8)), 0.15, 2.5)
    lam = model.expected_detections(centre_range, size)
    count = np.where(detected, 1 + rng.poisson(np.maximum(lam - 1.0, 0.0)), 0)
    count = np.minimum(count, 40)
    pair = np.repeat(np.arange(len(cx)), count)
    n = len(pair)
    # Sensor position in the object's body frame decides which edges face it.
    c, s = np.cos(heading), np.sin(heading)
    sbx = c * -dx + s * -dy  # R(-heading) (sensor - centre)
    sby = -s * -dx + c * -dy
    half_l, half_w = obj.length / 2, obj.width / 2
    # Edge order: front (+x), rear (-x), left (+y), right (-y); weight = projected length.
    gap = np.stack([sbx - half_l, -sbx - half_l, sby - half_w, -sby - half_w], axis=1)
    edge_len = np.stack([obj.width, obj.width, obj.length, obj.length], axis=1)
    dist = np.hypot(sbx, sby)[:, None]
    weight = np.where(gap > 0, edge_len * gap / np.maximum(dist, 1e-6), 0.0)
    cum = np.cumsum(weight, axis=1)
    pick = rng.random(n) * cum[pair, -1]
    edge = (pick[:, None] > cum[pair]).sum(axis=1)
    edge = np.minimum(edge, 3)
    hl, hw = half_l[pair], half_w[pair]
    bx, by = _face_points(rng, edge, hl, hw, sbx[pair], sby[pair], model)
    # Wheels: side-face points near an axle (wheelbase 0.6 L) spin: micro-Doppler (an interior
    # point on a side face's pick is a wheel only within half a metre of that side).
    axle = 0.3 * obj.length[pair]
    wheel = (edge >= 2) & (np.abs(np.abs(by) - hw) < 0.5) & (np.minimum(np.abs(bx - axle), np.abs(bx + axle)) < model.wheel_half_window)
    wheel &= np.isin(obj.label[pair], _WHEELED)
    spin = np.where(wheel, rng.uniform(-1.0, 1.0, n) * obj.speed[pair], 0.0)
    hc, hs = c[pair], s[pair]
    px = cx[pair] + hc * bx - hs * by
    py = cy[pair] + hs * bx + hc * by
    # Rigid-body velocity of the point over ground, in car axes, plus the wheel spin.
    vcx, vcy = geometry.rotate(obj.vx, obj.vy, -ego.yaw)
    omega = obj.yaw_rate[pair]
    pvx = vcx[pair] - omega * (py - cy[pair]) + spin * hc
    pvy = vcy[pair] + omega * (px - cx[pair]) + spin * hs
    lx, ly = px - mount[pair, 0], py - mount[pair, 1]
    true_range = np.hypot(lx, ly)
    los = np.arctan2(ly, lx)
    true_az = geometry.wrap_angle(los - mount[pair, 2])
    true_vr = pvx * np.cos(los) + pvy * np.sin(los)
    visible = (true_range <= noise.max_range) & (np.abs(true_az) <= noise.fov_half) & (true_range > 0.3)
    pair, true_range, true_az, true_vr = pair[visible], true_range[visible], true_az[visible], true_vr[visible]
    columns = measure(rng, sensor_id[pair], ego.take(pair), true_range, true_az, true_vr, noise)
    columns["true_x_seq"], columns["true_y_seq"] = geometry.car_to_sequence(
        px[visible], py[visible], ego.x[pair], ego.y[pair], ego.yaw[pair])
    return pair, columns


def clutter_detections(rng, sensor_id, ego: EgoAtScan, mean_count: float, model: RadarModel):
    """Static clutter and ghosts per scan (label STATIC, no track).

    Static returns have a compensated Doppler of zero plus noise; ghosts (multipath,
    ``ghost_fraction`` of them) carry a spurious Doppler of std ``ghost_doppler_std``.

    Returns:
        ``(scan_index, columns)`` like :func:`object_detections`.
    """
    noise = model.noise
    count = rng.poisson(mean_count, len(sensor_id))
    scan = np.repeat(np.arange(len(sensor_id)), count)
    n = len(scan)
    true_range = 1.0 + (noise.max_range - 1.0) * np.sqrt(rng.random(n))  # uniform over area
    true_az = rng.uniform(-noise.fov_half, noise.fov_half, n)
    ghost = rng.random(n) < model.ghost_fraction
    true_vr = np.where(ghost, rng.normal(0.0, model.ghost_doppler_std, n), 0.0)
    columns = measure(rng, sensor_id[scan], ego.take(scan), true_range, true_az, true_vr, noise)
    return scan, columns
