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

Velocity: a robust (Huber) least-squares fit of ``vr_i = vx cos(phi_i) + vy sin(phi_i)``
over the whole cluster, solved through the eigen-decomposition of the 2x2 normal matrix
``N = A^T W A``. A direction with eigenvalue ``lambda`` has variance ``s^2 / lambda``;
where that would exceed ``observable_std^2`` the direction counts as unobservable: the
solution has no component along it (the minimum-norm solution) and its variance is
``unobserved_std^2``. A cluster of two detections informs one direction only (rank 1).
``s`` is the Doppler noise std, raised to the residual RMS when a cluster of n >= 3 fits
worse than the noise (rotation, micro-Doppler the weights did not remove).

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
    """Per-cluster Doppler velocity: ``velocity [C, 2]``, ``covariance [C, 2, 2]``, ``rank [C]``,
    the residual RMS of the fit and the detections' weights ``[N]`` (1 for inliers)."""

    velocity: np.ndarray
    covariance: np.ndarray
    rank: np.ndarray
    residual_rms: np.ndarray
    weights: np.ndarray


def doppler_velocity(angle, vr, starts, counts, doppler_std: float, unobserved_std: float,
                     inflate_with_residuals: bool = True, observable_std: float | None = None,
                     robust_k: float | None = 3.0, iterations: int = 10, spread_std: float = 0.0,
                     angle_variance=None, min_aperture_ratio: float = 10.0) -> VelocityFit:
    """Robust least-squares Cartesian velocity of every cluster from its Doppler values.

    Wheels (micro-Doppler) give a few detections Doppler values far off the body's: the
    fit is a Huber M-estimate (iteratively reweighted least squares), which weights a
    detection by ``min(1, k σ / |residual|)``, so one wheel cannot drag the velocity. A
    cluster of two detections is exactly determined (no residual to see a wheel by, and
    its tangential part amplifies any error): only its better-observed direction counts,
    rank 1.

    Args:
        angle: line-of-sight angle of every detection in the tracking frame (rad).
        vr: compensated Doppler of every detection (m/s).
        starts, counts: cluster slices into ``angle``/``vr`` (contiguous, in order).
        doppler_std: Doppler noise standard deviation (m/s).
        unobserved_std: std assigned to an unobservable velocity direction (m/s).
        inflate_with_residuals: use the (weighted) residual RMS as noise when it is larger.
        observable_std: a direction whose least-squares std would exceed this (m/s) is
            treated as unobserved: the minimum-norm solution leaves it out and it gets
            ``unobserved_std``. A narrow cluster's tangential estimate amplifies errors the
            Doppler noise does not describe (micro-Doppler at the wheels, the body's
            rotation) by 1/sqrt(λ_minor), so trusting it up to ``unobserved_std`` gives
            wild, over-confident velocities. Default: ``unobserved_std``.
        robust_k: Huber's threshold in Doppler stds (None: plain least squares).
        iterations: reweighting rounds of the Huber fit.
        spread_std: std (m/s) of a detection's Doppler about the body's (wheels, rotation),
            the noise floor of a cluster whose fit has fewer than two residual degrees of
            freedom, where the residuals cannot show the spread (one or two detections, or
            three with both directions observed).
        angle_variance: variance (rad²) of every detection's measured angle. The fit takes
            the angles as exact; its tangential direction is kept only where the cluster's
            spread of angles across it exceeds ``min_aperture_ratio`` times what the angle
            noise alone spreads ``n`` points by (``(n - 1)`` times the mean variance). Below
            that the "aperture" is noise, and the fitted tangential velocity is regression
            dilution, biased to zero whatever the true speed (a point target seen n times).
        min_aperture_ratio: see ``angle_variance``.

    Example:
        >>> phi = np.array([0.0, np.pi / 4, np.pi / 2])
        >>> vr = 3.0 * np.cos(phi) + 4.0 * np.sin(phi)
        >>> fit = doppler_velocity(phi, vr, np.array([0]), np.array([3]), 0.1, 30.0)
        >>> fit.velocity.round(6).tolist(), int(fit.rank[0])
        ([[3.0, 4.0]], 2)
    """
    c, s = np.cos(angle), np.sin(angle)
    starts, counts = np.asarray(starts), np.asarray(counts)
    cluster = np.repeat(np.arange(len(starts)), counts)
    cut_std = unobserved_std if observable_std is None else observable_std
    if angle_variance is None:
        aperture_floor = np.zeros(len(starts))
    else:
        mean_angle_variance = np.add.reduceat(np.broadcast_to(angle_variance, angle.shape), starts) / counts
        aperture_floor = min_aperture_ratio * (counts - 1) * mean_angle_variance

    def solve(weights, var_noise):
        """Minimum-norm weighted least squares through the eigen-decomposition of the 2x2
        normal matrix (weights scaled so a cluster's largest is 1: uniform weights give
        plain least squares)."""
        w = weights / np.maximum.reduceat(weights, starts)[cluster]
        n_cc, n_cs, n_ss = (np.add.reduceat(w * a * b, starts) for a, b in ((c, c), (c, s), (s, s)))
        g_c, g_s = np.add.reduceat(w * c * vr, starts), np.add.reduceat(w * s * vr, starts)
        half_trace = 0.5 * (n_cc + n_ss)
        radius = np.hypot(0.5 * (n_cc - n_ss), n_cs)
        lam_major, lam_minor = half_trace + radius, np.maximum(half_trace - radius, 0.0)
        theta = 0.5 * np.arctan2(2.0 * n_cs, n_cc - n_ss)
        e1 = np.stack([np.cos(theta), np.sin(theta)], axis=1)
        e2 = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
        cut = var_noise / cut_std**2
        obs1 = lam_major > cut
        obs2 = (lam_minor > cut) & (counts >= 3) & (lam_minor > aperture_floor)
        p1 = np.where(obs1, (e1[:, 0] * g_c + e1[:, 1] * g_s) / np.where(obs1, lam_major, 1.0), 0.0)
        p2 = np.where(obs2, (e2[:, 0] * g_c + e2[:, 1] * g_s) / np.where(obs2, lam_minor, 1.0), 0.0)
        velocity = p1[:, None] * e1 + p2[:, None] * e2
        residual = vr - (c * velocity[cluster, 0] + s * velocity[cluster, 1])
        directions = ((obs1, lam_major, e1), (obs2, lam_minor, e2))
        return velocity, residual, w, obs1, obs2, directions

    var_noise = np.full(len(starts), doppler_std**2)
    weights = np.ones(len(angle))
    velocity, residual, w, obs1, obs2, directions = solve(weights, var_noise)
    if robust_k is not None:
        for _ in range(iterations):
            weights = np.minimum(1.0, robust_k * doppler_std / np.maximum(np.abs(residual), 1e-12))
            velocity, residual, w, obs1, obs2, directions = solve(weights, var_noise)
    # Residual variance with the weights as fractions of a detection (uniform weights: RSS / dof).
    dof = counts - obs1.astype(np.int64) - obs2.astype(np.int64)
    w_sum = np.add.reduceat(w, starts)
    rss = np.add.reduceat(w * residual * residual, starts) / w_sum * counts
    rms = np.sqrt(np.where(dof > 0, rss / np.maximum(dof, 1), 0.0))
    var_noise = np.where(dof < 2, max(doppler_std, spread_std) ** 2, var_noise)
    if inflate_with_residuals:
        inflated = (counts >= 3) & (dof > 0) & (rms**2 > var_noise)
        var_noise = np.where(inflated, rms**2, var_noise)
    if (var_noise != doppler_std**2).any():  # the observability cut moves with the noise
        velocity, residual, w, obs1, obs2, directions = solve(weights, var_noise)
    covariance = np.zeros((len(starts), 2, 2))
    for observed, lam, e in directions:
        var = np.where(observed, var_noise / np.where(observed, lam, 1.0), unobserved_std**2)
        covariance += var[:, None, None] * e[:, :, None] * e[:, None, :]
    return VelocityFit(velocity, covariance, obs1.astype(np.int8) + obs2.astype(np.int8), rms, w)
