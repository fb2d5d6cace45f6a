"""Synthetic linear-Gaussian sequences in the schema, for tests, examples and benchmarks.

The truth follows a constant-acceleration model with random acceleration increments; each
step has up to ``n_points`` points, each ``z = H x + v`` with its own random positive
definite ``R``. Ground truth and its mask are included, so losses and metrics can be run.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from estimators import keys
from estimators.measurements import SENSOR_POSE, RadarDetection, wrap_angle
from estimators.motion import ConstantAcceleration


def random_covariance(shape, dim: int, scale: float, generator: torch.Generator, dtype) -> torch.Tensor:
    """Random SPD matrices ``[*shape, dim, dim]`` with eigenvalues within [0.1, 1.1]·scale."""
    q, _ = torch.linalg.qr(torch.randn(*shape, dim, dim, generator=generator, dtype=torch.float64))
    eigenvalues = scale * (0.1 + torch.rand(*shape, dim, generator=generator, dtype=torch.float64))
    return ((q * eigenvalues[..., None, :]) @ q.mT).to(dtype)


def _propagate(x: torch.Tensor, F: torch.Tensor, Q: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Truth ``[N, T, 6]`` from ``x [N, 6]``: ``x_t = F_t x_{t-1} + w_t``, ``w_t ~ N(0, Q_t)`` (float64)."""
    f64, truth = torch.float64, [x]
    for t in range(1, F.shape[1]):
        noise = torch.linalg.cholesky(Q[:, t] + 1e-12 * torch.eye(6, dtype=f64)) @ torch.randn(len(x), 6, 1, generator=generator, dtype=f64)
        x = (F[:, t] @ x[..., None])[..., 0] + noise[..., 0]
        truth.append(x)
    return torch.stack(truth, 1)


def _point_mask(batch: int, steps: int, n_points: int, missed_probability: float, generator: torch.Generator) -> torch.Tensor:
    """Each point real with probability 0.7, the first unless the step is missed; a track's first point always."""
    mask = torch.rand(batch, steps, n_points, generator=generator) < 0.7
    mask[..., 0] = torch.rand(batch, steps, generator=generator) >= missed_probability
    mask[:, 0, 0] = True
    return mask


def _sequence(z, R, mask, dt, truth, dtype, context: dict | None = None) -> TensorDict:
    """The schema's ``[batch, steps]`` tensordict: each track starts at step 0 (its dt 0)."""
    batch, steps = dt.shape
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    dt[:, 0] = 0.0
    return TensorDict(
        {
            keys.MEASUREMENT_Z: z.to(dtype),
            keys.MEASUREMENT_R: R.to(dtype),
            keys.MEASUREMENT_MASK: mask,
            **{key: value.to(dtype) for key, value in (context or {}).items()},
            keys.DT: dt.to(dtype),
            keys.IS_INIT: is_init,
            keys.TARGET_STATE: truth.to(dtype),
            keys.TARGET_MASK: torch.ones(batch, steps, 6, dtype=torch.bool),
            keys.TARGET_RANGE: truth[..., :2].norm(dim=-1).to(dtype),
        },
        batch_size=[batch, steps],
    )


def random_sequence(
    batch: int = 8,
    steps: int = 50,
    n_points: int = 3,
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
    dt_range: tuple[float, float] = (0.05, 0.15),
    measurement_scale: float = 0.5,
    acceleration_increment_std: float = 0.5,
    missed_probability: float = 0.1,
) -> TensorDict:
    """A ``[batch, steps]`` tensordict with the schema's step inputs and targets.

    Args:
        batch: number of tracks.
        steps: T.
        n_points: P, points per step; each is real with probability ~0.7 (the first real
            with probability 1 - missed_probability).
        dtype: floating dtype of the outputs.
        seed: seeds everything.
        dt_range: per-track, per-step ``dt`` drawn uniformly in this range (seconds).
        measurement_scale: size of R's eigenvalues (m², (m/s)²).
        acceleration_increment_std: std of the truth's acceleration increment per step.
        missed_probability: probability that a step has no real point (never the first).

    Example:
        >>> seq = random_sequence(batch=2, steps=5)
        >>> seq.batch_size
        torch.Size([2, 5])
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    dt = dt_range[0] + (dt_range[1] - dt_range[0]) * torch.rand(batch, steps, generator=g, dtype=f64)
    motion = ConstantAcceleration(noise_std=acceleration_increment_std).double()
    F, Q = motion(dt)
    x = torch.cat([20 * torch.randn(batch, 2, generator=g, dtype=f64), 5 * torch.randn(batch, 2, generator=g, dtype=f64),
                   torch.randn(batch, 2, generator=g, dtype=f64)], -1)
    truth = _propagate(x, F, Q, g)
    R = random_covariance((batch, steps, n_points), 4, measurement_scale, g, f64)
    noise = (torch.linalg.cholesky(R) @ torch.randn(batch, steps, n_points, 4, 1, generator=g, dtype=f64))[..., 0]
    z = truth[:, :, None, :4] + noise
    mask = _point_mask(batch, steps, n_points, missed_probability, g)
    mask[:, 0, 1:] = mask[:, 0, 1:] | (n_points > 1)
    return _sequence(z, R, mask, dt, truth, dtype)


def random_radar_sequence(
    batch: int = 8,
    steps: int = 50,
    n_points: int = 2,
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
    dt_range: tuple[float, float] = (0.05, 0.15),
    distance_range: tuple[float, float] = (20.0, 50.0),
    acceleration_increment_std: float = 0.5,
    missed_probability: float = 0.1,
    min_distance: float = 8.0,
) -> TensorDict:
    """Point targets seen by radars as raw detections (:class:`~estimators.measurements.RadarDetection`).

    The truth is :func:`random_sequence`'s constant-acceleration motion, starting
    ``distance_range`` metres from the origin (initial acceleration std 1 m/s² per axis);
    tracks that come within ``min_distance`` of the origin (through the car) are drawn again;
    each point comes from one of four sensors mounted at a car's corners (poses about the
    origin, facing ±25° and ±85°) and is ``h(x) + v`` with a diagonal ``R`` of range std
    0.1-0.3 m, azimuth std 0.5-2° and range-rate std 0.05-0.2 m/s. The sensor poses are the
    ``("measurement", "sensor_pose")`` context.

    Example:
        >>> seq = random_radar_sequence(batch=2, steps=5)
        >>> seq["measurement", "z"].shape, seq["measurement", "sensor_pose"].shape
        (torch.Size([2, 5, 2, 3]), torch.Size([2, 5, 2, 3]))
    """
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    # Draw spare tracks, keep those that stay clear of the car.
    draws = 4 * batch
    dt = dt_range[0] + (dt_range[1] - dt_range[0]) * torch.rand(draws, steps, generator=g, dtype=f64)
    F, Q = ConstantAcceleration(noise_std=acceleration_increment_std).double()(dt)
    distance = distance_range[0] + (distance_range[1] - distance_range[0]) * torch.rand(draws, generator=g, dtype=f64)
    bearing = 2 * math.pi * torch.rand(draws, generator=g, dtype=f64)
    x = torch.cat([torch.stack([distance * bearing.cos(), distance * bearing.sin()], -1),
                   3 * torch.randn(draws, 2, generator=g, dtype=f64), torch.randn(draws, 2, generator=g, dtype=f64)], -1)
    truth = _propagate(x, F, Q, g)
    clear = (truth[..., :2].norm(dim=-1).amin(-1) >= min_distance).nonzero()[:batch, 0]
    if len(clear) < batch:
        raise ValueError(f"min_distance {min_distance} m: too few tracks stay that far away; lower it or widen distance_range")
    truth, dt = truth[clear], dt[clear]
    mountings = torch.tensor([[3.7, -0.9, -1.48], [3.9, -0.7, -0.44], [3.9, 0.7, 0.44], [3.7, 0.9, 1.48]], dtype=f64)
    pose = mountings[torch.randint(0, 4, (batch, steps, n_points), generator=g)]
    stds = torch.stack([0.1 + 0.2 * torch.rand(batch, steps, n_points, generator=g, dtype=f64),
                        math.radians(0.5) + math.radians(1.5) * torch.rand(batch, steps, n_points, generator=g, dtype=f64),
                        0.05 + 0.15 * torch.rand(batch, steps, n_points, generator=g, dtype=f64)], -1)
    R = torch.diag_embed(stds**2)
    clean = RadarDetection().h(truth[:, :, None, :].expand(batch, steps, n_points, 6), {SENSOR_POSE: pose})
    z = clean + stds * torch.randn(batch, steps, n_points, 3, generator=g, dtype=f64)
    z[..., 1] = wrap_angle(z[..., 1])
    mask = _point_mask(batch, steps, n_points, missed_probability, g)
    return _sequence(z, R, mask, dt, truth, dtype, {SENSOR_POSE: pose})


FLOAT32_FLOOR = 256 * torch.finfo(torch.float32).eps  # relative to a result's largest magnitude


def float32_error(value: torch.Tensor, truth: torch.Tensor, known: torch.Tensor | None = None) -> float:
    """Largest error of ``value`` against a float64 ``truth``, relative to the truth's largest
    magnitude, over the entries ``known`` (default: where the truth is finite)."""
    value, truth = value.detach(), truth.detach()
    known = torch.isfinite(truth) if known is None else known
    if not known.any():
        return 0.0
    error = (value.double() - truth)[known].abs().max()
    return float(error / truth[known].abs().max().clamp_min(torch.finfo(torch.float64).tiny))


def assert_as_accurate_as(value: torch.Tensor, reference: torch.Tensor, truth: torch.Tensor, name: str = "") -> None:
    """A fast path's result is as accurate as the torch reference's in the same dtype.

    float64: equal to the truth (the float64 reference) up to float64 rounding. float32: its
    error against the float64 ``truth`` is at most twice the float32 ``reference``'s, or a
    floor of 256 float32 ulps of the result's scale where both sit at rounding level. A bound
    on the float32 difference itself would depend on the CPU's summation order and SIMD
    level; this one follows from float32's own error on the case at hand. Entries the truth
    does not know (NaN) must be unknown in ``value`` too; in float32, those the reference does
    not know (a float32 covariance can fail a definiteness check that float64 passes).

    Example:
        >>> truth = torch.tensor([1.0, 2.0], dtype=torch.float64)
        >>> assert_as_accurate_as(truth.float(), truth.float(), truth)
    """
    label = f"{name}: " if name else ""
    pattern = truth if value.dtype == torch.float64 else reference
    assert torch.equal(torch.isfinite(value), torch.isfinite(pattern)), f"{label}non-finite where the reference is finite, or not"
    if value.dtype == torch.float64:
        torch.testing.assert_close(value, truth, rtol=1e-8, atol=1e-10, equal_nan=True, msg=lambda m: f"{label}{m}")
        return
    known = torch.isfinite(truth) & torch.isfinite(reference)
    error, bound = float32_error(value, truth, known), max(FLOAT32_FLOOR, 2 * float32_error(reference, truth, known))
    assert error <= bound, f"{label}float32 error {error:.3g} of the result's scale, the reference's bound {bound:.3g}"


def shipped_filters() -> dict:
    """A builder of every filter and measurement model the project ships, by name, with
    default settings (the export tests and ``benchmarks/bench_export.py`` run each).

    Example:
        >>> sorted(shipped_filters())[:3]
        ['EKF-raw-detections', 'EKF-visible-face', 'IMM']
    """
    from estimators import (IMM, KalmanFilter, KalmanNet, OracleFilter, Position, UnscentedKalmanFilter, VisibleFace,
                            VisibleFaceDetection)

    return {
        "KF": lambda: KalmanFilter(),
        "KF-position": lambda: KalmanFilter(measurement=Position()),
        "EKF-raw-detections": lambda: KalmanFilter(measurement=RadarDetection()),
        "EKF-visible-face": lambda: KalmanFilter(measurement=VisibleFace()),
        "UKF-visible-face-detections": lambda: UnscentedKalmanFilter(measurement=VisibleFaceDetection()),
        "IMM": lambda: IMM(),
        "IMM-raw-detections": lambda: IMM(measurement=RadarDetection()),
        "KalmanNet": lambda: KalmanNet(),
        "oracle": lambda: OracleFilter(),
    }
