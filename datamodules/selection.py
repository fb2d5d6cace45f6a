"""The paper's per-scan cluster protocol, vectorised over all clusters of a sequence.

A cluster is the detections of one track in one scan. Detections arrive sorted by
cluster, and within a cluster by compensated Doppler, ties broken by file order (a
stable sort), so "minimum", "median" and "maximum" Doppler are positions in that order.

Selection (P = 4 points per step):
    * n <= 3 detections: all of them (ascending Doppler) plus their mean; n = 1 gives the
      detection alone, since its "mean" is the same measurement and updating twice with it
      would count it twice;
    * n > 3: the detections of minimum, median (lower median, index (n-1)//2 for even n)
      and maximum Doppler, plus the mean of those three.

Velocity: least squares of ``vr_i = vx cos(phi_i) + vy sin(phi_i)`` over the whole
cluster, solved through the eigen-decomposition of the 2x2 normal matrix
``N = A^T A``. A direction with eigenvalue ``lambda`` has variance ``s^2 / lambda``;
where that would exceed ``unobserved_std^2`` the direction counts as unobservable: the
solution has no component along it (the minimum-norm solution) and its variance is
``unobserved_std^2``. ``s`` is the Doppler noise std, raised to the residual RMS when a
cluster of n >= 3 fits worse than the noise (wheel micro-Doppler, rotation).

Example:
    >>> import numpy as np
    >>> starts, counts = np.array([0]), np.array([1])
    >>> fit = doppler_velocity(np.array([0.0]), np.array([5.0]), starts, counts, 0.1, 30.0)
    >>> fit.velocity.round(6).tolist(), int(fit.rank[0])
    ([[5.0, 0.0]], 1)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_POINTS = 4


def select_points(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which detections of each cluster become measurement points.

    Args:
        counts: detections per cluster (>= 1), clusters stored contiguously.

    Returns:
        ``(offsets, n_raw)``: ``offsets[c, j]`` is the j-th chosen detection's position
        within cluster c (``-1`` where unused; shape ``[C, 3]``), ``n_raw[c]`` how many
        detections are chosen. The mean point is added by the caller when ``n_raw > 1``.

    Example:
        >>> offsets, n_raw = select_points(np.array([1, 2, 3, 4, 7]))
        >>> offsets.tolist()
        [[0, -1, -1], [0, 1, -1], [0, 1, 2], [0, 1, 3], [0, 3, 6]]
    """
    counts = np.asarray(counts)
    if (counts < 1).any():
        raise ValueError("every cluster needs at least one detection")
    small = counts <= 3
    offsets = np.full((len(counts), 3), -1, dtype=np.int64)
    j = np.arange(3)
    offsets[small] = np.where(j[None, :] < counts[small, None], j[None, :], -1)
    large = counts[~small]
    offsets[~small] = np.stack([np.zeros_like(large), (large - 1) // 2, large - 1], axis=1)
    return offsets, np.minimum(counts, 3)


@dataclass
class VelocityFit:
    """Per-cluster Doppler velocity: ``velocity [C, 2]``, ``covariance [C, 2, 2]``, ``rank [C]``."""

    velocity: np.ndarray
    covariance: np.ndarray
    rank: np.ndarray
    residual_rms: np.ndarray


def doppler_velocity(angle, vr, starts, counts, doppler_std: float, unobserved_std: float,
                     inflate_with_residuals: bool = True, observable_std: float | None = None) -> VelocityFit:
    """Least-squares Cartesian velocity of every cluster from its Doppler values.

    Args:
        angle: line-of-sight angle of every detection in the tracking frame (rad).
        vr: compensated Doppler of every detection (m/s).
        starts, counts: cluster slices into ``angle``/``vr`` (contiguous, in order).
        doppler_std: Doppler noise standard deviation (m/s).
        unobserved_std: std assigned to an unobservable velocity direction (m/s).
        inflate_with_residuals: use the residual RMS as noise when it is larger.
        observable_std: a direction whose least-squares std would exceed this (m/s) is
            treated as unobserved: the minimum-norm solution leaves it out and it gets
            ``unobserved_std``. A narrow cluster's tangential estimate amplifies errors the
            Doppler noise does not describe (micro-Doppler at the wheels, the body's
            rotation) by 1/sqrt(λ_minor), so trusting it up to ``unobserved_std`` gives
            wild, over-confident velocities. Default: ``unobserved_std``.

    Example:
        >>> phi = np.array([0.0, np.pi / 2])
        >>> fit = doppler_velocity(phi, np.array([3.0, 4.0]), np.array([0]), np.array([2]), 0.1, 30.0)
        >>> fit.velocity.round(6).tolist(), np.abs(fit.covariance[0]).round(6).tolist()
        ([[3.0, 4.0]], [[0.01, 0.0], [0.0, 0.01]])
    """
    c, s = np.cos(angle), np.sin(angle)
    starts = np.asarray(starts)
    n_cc = np.add.reduceat(c * c, starts)
    n_cs = np.add.reduceat(c * s, starts)
    n_ss = np.add.reduceat(s * s, starts)
    g_c = np.add.reduceat(c * vr, starts)
    g_s = np.add.reduceat(s * vr, starts)
    # Closed-form eigen-decomposition of the symmetric 2x2 normal matrix.
    half_trace = 0.5 * (n_cc + n_ss)
    radius = np.hypot(0.5 * (n_cc - n_ss), n_cs)
    lam_major, lam_minor = half_trace + radius, np.maximum(half_trace - radius, 0.0)
    theta = 0.5 * np.arctan2(2.0 * n_cs, n_cc - n_ss)
    e1 = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    e2 = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    var_noise = np.full(len(starts), doppler_std**2)

    def solve(var_noise):
        cut = var_noise / (unobserved_std if observable_std is None else observable_std) ** 2
        obs1, obs2 = lam_major > cut, lam_minor > cut
        p1 = np.where(obs1, (e1[:, 0] * g_c + e1[:, 1] * g_s) / np.where(obs1, lam_major, 1.0), 0.0)
        p2 = np.where(obs2, (e2[:, 0] * g_c + e2[:, 1] * g_s) / np.where(obs2, lam_minor, 1.0), 0.0)
        return p1[:, None] * e1 + p2[:, None] * e2, obs1, obs2

    velocity, obs1, obs2 = solve(var_noise)
    cluster = np.repeat(np.arange(len(starts)), counts)
    residual = vr - (c * velocity[cluster, 0] + s * velocity[cluster, 1])
    rss = np.add.reduceat(residual * residual, starts)
    dof = counts - obs1.astype(np.int64) - obs2.astype(np.int64)
    rms = np.sqrt(np.where(dof > 0, rss / np.maximum(dof, 1), 0.0))
    if inflate_with_residuals:
        inflated = (counts >= 3) & (dof > 0) & (rms**2 > var_noise)
        if inflated.any():
            var_noise = np.where(inflated, rms**2, var_noise)
            velocity, obs1, obs2 = solve(var_noise)
    var1 = np.where(obs1, var_noise / np.where(obs1, lam_major, 1.0), unobserved_std**2)
    var2 = np.where(obs2, var_noise / np.where(obs2, lam_minor, 1.0), unobserved_std**2)
    covariance = var1[:, None, None] * e1[:, :, None] * e1[:, None, :] + var2[:, None, None] * e2[:, :, None] * e2[:, None, :]
    return VelocityFit(velocity, covariance, obs1.astype(np.int8) + obs2.astype(np.int8), rms)
