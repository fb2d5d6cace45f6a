"""Synthetic linear-Gaussian sequences in the schema, for tests, examples and benchmarks.

The truth follows a constant-acceleration model with random acceleration increments; each
step has up to ``n_points`` points, each ``z = H x + v`` with its own random positive
definite ``R``. Ground truth and its mask are included, so losses and metrics can be run.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from estimators import keys
from estimators.motion import ConstantAcceleration


def random_covariance(shape, dim: int, scale: float, generator: torch.Generator, dtype) -> torch.Tensor:
    """Random SPD matrices ``[*shape, dim, dim]`` with eigenvalues within [0.1, 1.1]·scale."""
    q, _ = torch.linalg.qr(torch.randn(*shape, dim, dim, generator=generator, dtype=torch.float64))
    eigenvalues = scale * (0.1 + torch.rand(*shape, dim, generator=generator, dtype=torch.float64))
    return ((q * eigenvalues[..., None, :]) @ q.mT).to(dtype)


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
    truth = []
    for t in range(steps):
        if t > 0:
            noise = torch.linalg.cholesky(Q[:, t] + 1e-12 * torch.eye(6, dtype=f64)) @ torch.randn(batch, 6, 1, generator=g, dtype=f64)
            x = (F[:, t] @ x[..., None])[..., 0] + noise[..., 0]
        truth.append(x)
    truth = torch.stack(truth, 1)
    R = random_covariance((batch, steps, n_points), 4, measurement_scale, g, f64)
    noise = (torch.linalg.cholesky(R) @ torch.randn(batch, steps, n_points, 4, 1, generator=g, dtype=f64))[..., 0]
    z = truth[:, :, None, :4] + noise
    mask = torch.rand(batch, steps, n_points, generator=g) < 0.7
    mask[..., 0] = torch.rand(batch, steps, generator=g) >= missed_probability
    mask[:, 0, 0] = True
    mask[:, 0, 1:] = mask[:, 0, 1:] | (n_points > 1)
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    dt[:, 0] = 0.0
    return TensorDict(
        {
            keys.MEASUREMENT_Z: z.to(dtype),
            keys.MEASUREMENT_R: R.to(dtype),
            keys.MEASUREMENT_MASK: mask,
            keys.DT: dt.to(dtype),
            keys.IS_INIT: is_init,
            keys.TARGET_STATE: truth.to(dtype),
            keys.TARGET_MASK: torch.ones(batch, steps, 6, dtype=torch.bool),
            keys.TARGET_RANGE: truth[..., :2].norm(dim=-1).to(dtype),
        },
        batch_size=[batch, steps],
    )
