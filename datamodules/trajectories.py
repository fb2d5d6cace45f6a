"""Manoeuvre programs for simulated vehicles, integrated to a 100 Hz ground truth.

A program is a list of segments, each holding a manoeuvre label, a duration and the
longitudinal acceleration and yaw rate driven during it (piecewise constant, except the
lane change, whose yaw rate is a half-cosine, and the ramps between turns). It is
integrated by the trapezoidal rule on the 100 Hz grid, so the ground truth is exactly
the integral of its own velocities to O(dt^2) (sub-millimetre); the state at any time in
between is the linear interpolation of the samples, the same rule the converter uses.

Example:
    >>> import numpy as np
    >>> from datamodules.layout import Manoeuvre
    >>> segs = [Segment(Manoeuvre.CRUISE, 2.0), Segment(Manoeuvre.ACCELERATE, 1.0, accel=2.0)]
    >>> track = integrate(segs, x=0.0, y=0.0, yaw=0.0, speed=10.0)
    >>> round(float(track["x"][100]), 6), round(float(track["speed"][-1]), 1)
    (10.0, 12.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datamodules.layout import Manoeuvre

SAMPLE_RATE_HZ = 100
DT = 1.0 / SAMPLE_RATE_HZ


@dataclass
class Segment:
    """One manoeuvre held for ``duration`` seconds.

    ``yaw_rate`` is constant unless ``lane_change`` is set, in which case the yaw rate is
    ``yaw_rate * cos(pi t / duration)`` (heading goes out and back: a lateral shift);
    ``yaw_rate_end`` makes the yaw rate ramp linearly (a clothoid between turns).
    """

    manoeuvre: Manoeuvre
    duration: float
    accel: float = 0.0
    yaw_rate: float = 0.0
    lane_change: bool = False
    yaw_rate_end: float | None = None


def _controls(segments: list[Segment]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = sum(int(round(s.duration * SAMPLE_RATE_HZ)) for s in segments) + 1
    accel = np.zeros(n)
    yaw_rate = np.zeros(n)
    label = np.zeros(n, dtype=np.int8)
    i = 0
    for seg in segments:
        m = int(round(seg.duration * SAMPLE_RATE_HZ))
        if m == 0:
            continue
        t = np.arange(m) * DT
        accel[i : i + m] = seg.accel
        if seg.lane_change:
            yaw_rate[i : i + m] = seg.yaw_rate * np.cos(np.pi * t / seg.duration)
        elif seg.yaw_rate_end is not None:
            yaw_rate[i : i + m] = seg.yaw_rate + (seg.yaw_rate_end - seg.yaw_rate) * t / seg.duration
        else:
            yaw_rate[i : i + m] = seg.yaw_rate
        label[i : i + m] = int(seg.manoeuvre)
        i += m
    accel[-1], yaw_rate[-1], label[-1] = accel[-2], yaw_rate[-2], label[-2]
    return accel, yaw_rate, label


def _cumtrapz(values: np.ndarray, start: float) -> np.ndarray:
    out = np.empty_like(values)
    out[0] = start
    np.cumsum(0.5 * (values[1:] + values[:-1]) * DT, out=out[1:])
    out[1:] += start
    return out


def integrate(segments: list[Segment], x: float, y: float, yaw: float, speed: float) -> dict[str, np.ndarray]:
    """Integrate a program from an initial pose and speed.

    Returns:
        Arrays on the 100 Hz grid (sample k at ``k * DT`` s): x, y, yaw, speed,
        yaw_rate, accel (longitudinal), vx, vy, ax, ay and manoeuvre (int8).
    """
    accel, yaw_rate, label = _controls(segments)
    speed_t = _cumtrapz(accel, speed)
    # Programs are built so speed stays >= 0; clip only float round-off near standstill.
    speed_t = np.maximum(speed_t, 0.0)
    yaw_t = _cumtrapz(yaw_rate, yaw)
    vx, vy = speed_t * np.cos(yaw_t), speed_t * np.sin(yaw_t)
    ax = accel * np.cos(yaw_t) - speed_t * yaw_rate * np.sin(yaw_t)
    ay = accel * np.sin(yaw_t) + speed_t * yaw_rate * np.cos(yaw_t)
    return {
        "x": _cumtrapz(vx, x), "y": _cumtrapz(vy, y), "yaw": yaw_t, "speed": speed_t,
        "yaw_rate": yaw_rate, "accel": accel, "vx": vx, "vy": vy, "ax": ax, "ay": ay, "manoeuvre": label,
    }


def random_vehicle_program(rng: np.random.Generator, duration: float, speed: float, max_speed: float = 20.0,
                           turn_radius=(15.0, 80.0)) -> list[Segment]:
    """A random sequence of road manoeuvres lasting at least ``duration`` seconds.

    Cruise, accelerate, decelerate, brake (possibly to standstill), turns and lane changes,
    with durations chosen so speed stays within ``[0, max_speed]``.
    """
    segments: list[Segment] = []
    total = 0.0
    v = speed
    while total < duration:
        if v < 0.5:
            kind = rng.choice(["standstill", "accelerate"], p=[0.3, 0.7]) if segments else "accelerate"
        else:
            kind = rng.choice(
                ["cruise", "accelerate", "decelerate", "brake", "turn", "lane_change"],
                p=[0.28, 0.16, 0.14, 0.08, 0.2, 0.14],
            )
        if kind == "standstill":
            seg = Segment(Manoeuvre.STANDSTILL, float(rng.uniform(1.0, 3.0)))
            v = 0.0
        elif kind == "cruise":
            seg = Segment(Manoeuvre.CRUISE, float(rng.uniform(1.5, 6.0)))
        elif kind == "accelerate":
            a = float(rng.uniform(0.8, 3.0))
            room = max_speed - v
            if room < 1.0:
                seg = Segment(Manoeuvre.CRUISE, float(rng.uniform(1.5, 4.0)))
            else:
                seg = Segment(Manoeuvre.ACCELERATE, float(min(rng.uniform(1.5, 5.0), room / a)), accel=a)
        elif kind in ("decelerate", "brake"):
            a = float(rng.uniform(-2.0, -0.6) if kind == "decelerate" else rng.uniform(-7.0, -3.5))
            longest = v / -a
            label = Manoeuvre.DECELERATE if kind == "decelerate" else Manoeuvre.BRAKE
            t = min(float(rng.uniform(1.0, 4.0)), longest)
            t = math.floor(t * SAMPLE_RATE_HZ) / SAMPLE_RATE_HZ  # on the grid: never below 0 m/s
            seg = Segment(label, t, accel=a) if t > 0 else Segment(Manoeuvre.CRUISE, 1.0)
        elif kind == "turn":
            radius = float(rng.uniform(*turn_radius))
            sign = rng.choice([-1.0, 1.0])
            omega = sign * v / radius
            heading_change = math.radians(rng.uniform(25.0, 90.0))
            seg = Segment(Manoeuvre.TURN_LEFT if sign > 0 else Manoeuvre.TURN_RIGHT,
                          min(heading_change / abs(omega), 12.0), yaw_rate=omega)
        else:
            t = float(rng.uniform(3.0, 6.0))
            sign = rng.choice([-1.0, 1.0])
            # Heading out and back by a half-cosine yaw rate; lateral shift ~ 3.5 m.
            peak_heading = min(3.5 * math.pi / (2.0 * max(v, 1.0) * t), 0.35)
            seg = Segment(Manoeuvre.LANE_CHANGE_LEFT if sign > 0 else Manoeuvre.LANE_CHANGE_RIGHT, t,
                          yaw_rate=sign * peak_heading * math.pi / t, lane_change=True)
        segments.append(seg)
        v = max(v + seg.accel * round(seg.duration * SAMPLE_RATE_HZ) / SAMPLE_RATE_HZ, 0.0)
        total += seg.duration
    return segments


def walk_program(rng: np.random.Generator, duration: float) -> list[Segment]:
    """Pedestrians and cyclists: constant speed, slowly wandering heading."""
    segments = []
    total = 0.0
    while total < duration:
        seg = Segment(Manoeuvre.WALK, float(rng.uniform(2.0, 5.0)), yaw_rate=float(rng.normal(0.0, 0.15)))
        segments.append(seg)
        total += seg.duration
    return segments


def figure_eight_track(duration: float, centre_x: float, centre_y: float, half_width: float,
                       crossing_speed: float) -> dict[str, np.ndarray]:
    """Figure-eights as a lemniscate of Gerono, in closed form (exactly periodic).

    Lateral ``y = c_y + a sin(W t)``, longitudinal ``x = c_x + (a/2) sin(2 W t)``: two
    lobes left and right of ``(c_x, c_y)``, crossing it at ``crossing_speed``
    (``a W sqrt(2)``), slower in the tight ends of the lobes. The manoeuvre is the sign
    of the curvature (turn left / turn right), switching at every crossing.
    """
    omega = crossing_speed / (half_width * math.sqrt(2.0))
    t = np.arange(int(round(duration * SAMPLE_RATE_HZ)) + 1) * DT
    phase = omega * t
    a = half_width
    x = centre_x + 0.5 * a * np.sin(2 * phase)
    y = centre_y + a * np.sin(phase)
    vx, vy = a * omega * np.cos(2 * phase), a * omega * np.cos(phase)
    ax, ay = -2.0 * a * omega**2 * np.sin(2 * phase), -a * omega**2 * np.sin(phase)
    speed = np.hypot(vx, vy)
    yaw = np.unwrap(np.arctan2(vy, vx))
    yaw_rate = (vx * ay - vy * ax) / speed**2
    label = np.where(yaw_rate >= 0, int(Manoeuvre.TURN_LEFT), int(Manoeuvre.TURN_RIGHT)).astype(np.int8)
    return {
        "x": x, "y": y, "yaw": yaw, "speed": speed, "yaw_rate": yaw_rate, "accel": (vx * ax + vy * ay) / speed,
        "vx": vx, "vy": vy, "ax": ax, "ay": ay, "manoeuvre": label,
    }


def follow_road_program(rng: np.random.Generator, duration: float, speed: float) -> list[Segment]:
    """A road with curves, speed changes and hard braking, for the ``follow`` scene."""
    segments: list[Segment] = [Segment(Manoeuvre.CRUISE, 8.0)]
    total = 8.0
    v = speed
    cycle = 0
    while total < duration:
        choice = cycle % 5
        if choice == 0:  # a curve
            radius = float(rng.uniform(40.0, 120.0))
            sign = 1.0 if rng.random() < 0.5 else -1.0
            seg = Segment(Manoeuvre.TURN_LEFT if sign > 0 else Manoeuvre.TURN_RIGHT,
                          math.radians(rng.uniform(30.0, 80.0)) * radius / max(v, 1.0), yaw_rate=sign * v / radius)
        elif choice == 1:
            seg = Segment(Manoeuvre.ACCELERATE, float(rng.uniform(2.0, 4.0)), accel=float(rng.uniform(1.0, 2.0)))
            if v + seg.accel * seg.duration > 22.0:
                seg = Segment(Manoeuvre.CRUISE, 3.0)
        elif choice == 2:  # hard braking to a low speed
            a = float(rng.uniform(-6.0, -4.0))
            t = math.floor(max(v - 3.0, 0.0) / -a * SAMPLE_RATE_HZ) / SAMPLE_RATE_HZ
            seg = Segment(Manoeuvre.BRAKE, t, accel=a) if t > 0 else Segment(Manoeuvre.CRUISE, 2.0)
        elif choice == 3:
            seg = Segment(Manoeuvre.ACCELERATE, float(rng.uniform(3.0, 6.0)), accel=float(rng.uniform(1.5, 2.5)))
            if v + seg.accel * seg.duration > 22.0:
                seg = Segment(Manoeuvre.CRUISE, 3.0)
        else:
            seg = Segment(Manoeuvre.CRUISE, float(rng.uniform(2.0, 5.0)))
        segments.append(seg)
        v = max(v + seg.accel * round(seg.duration * SAMPLE_RATE_HZ) / SAMPLE_RATE_HZ, 0.0)
        total += seg.duration
        cycle += 1
    return segments
