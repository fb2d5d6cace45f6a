"""The b-point selection rule and the Doppler least-squares velocity on hand-made clusters."""

from __future__ import annotations

import numpy as np
import pytest

from datamodules.selection import doppler_velocity, select_points


def _choose(doppler):
    """Positions (in file order) the rule picks for one cluster, via the converter's sort."""
    doppler = np.asarray(doppler, dtype=float)
    order = np.lexsort((np.arange(len(doppler)), doppler))  # Doppler, ties by file order
    offsets, n_raw = select_points(np.array([len(doppler)]))
    return [int(order[o]) for o in offsets[0] if o >= 0], int(n_raw[0])


@pytest.mark.parametrize(
    "doppler, expected",
    [
        ([2.0], [0]),
        ([3.0, -1.0], [1, 0]),
        ([0.5, 0.2, 0.9], [1, 0, 2]),
        # n = 4 sorted: -2(3) 1(0) 4(2) 7(1): min row 3, lower median row 0, max row 1
        ([1.0, 7.0, 4.0, -2.0], [3, 0, 1]),
        # n = 7 sorted: 0.1(6) 0.3(2) 0.5(0) 0.8(4) 1.1(5) 1.2(1) 1.5(3): min 6, median 4, max 3
        ([0.5, 1.2, 0.3, 1.5, 0.8, 1.1, 0.1], [6, 4, 3]),
    ],
)
def test_selection_rule_on_hand_made_clusters(doppler, expected):
    chosen, n_raw = _choose(doppler)
    assert chosen == expected
    assert n_raw == min(len(doppler), 3)


def test_selection_ties_in_doppler_are_broken_by_file_order():
    # All equal: min = first row, median = row (7-1)//2 = 3, max = last row.
    assert _choose([1.0] * 7)[0] == [0, 3, 6]
    # Ties at the extremes: the first of the tied minima, the last of the tied maxima.
    assert _choose([0.0, 5.0, 0.0, 5.0, 2.0])[0] == [0, 4, 3]
    # A tie at the median of four: sorted 1(0) 3(1) 3(3) 9(2) -> lower median is row 1.
    assert _choose([1.0, 3.0, 9.0, 3.0])[0] == [0, 1, 2]


def test_selection_offsets_for_many_clusters_at_once():
    offsets, n_raw = select_points(np.array([1, 2, 3, 4, 5, 7, 8]))
    assert offsets.tolist() == [[0, -1, -1], [0, 1, -1], [0, 1, 2], [0, 1, 3], [0, 2, 4], [0, 3, 6], [0, 3, 7]]
    assert n_raw.tolist() == [1, 2, 3, 3, 3, 3, 3]
    with pytest.raises(ValueError):
        select_points(np.array([2, 0]))


def _cluster(velocity, angles):
    angles = np.asarray(angles, dtype=float)
    return angles, np.cos(angles) * velocity[0] + np.sin(angles) * velocity[1]


def test_least_squares_velocity_is_exact_on_noise_free_clusters():
    rng = np.random.default_rng(3)
    truths = rng.normal(0.0, 10.0, (5, 2))
    sizes = [2, 3, 5, 8, 13]
    angles, dopplers = [], []
    for v, n in zip(truths, sizes):
        a, d = _cluster(v, rng.uniform(-1.0, 1.0, n))
        angles.append(a)
        dopplers.append(d)
    counts = np.array(sizes)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    sigma = 0.1
    fit = doppler_velocity(np.concatenate(angles), np.concatenate(dopplers), starts, counts, sigma, 30.0)
    np.testing.assert_allclose(fit.velocity[1:], truths[1:], atol=1e-9)
    # Two detections are exactly determined: only the better-observed direction counts.
    assert fit.rank.tolist() == [1, 2, 2, 2, 2]
    major = np.linalg.eigh(fit.covariance[0])[1][:, 0]
    np.testing.assert_allclose(fit.velocity[0] @ major, truths[0] @ major, atol=1e-9)
    for k, a in enumerate(angles[1:], start=1):
        A = np.stack([np.cos(a), np.sin(a)], axis=1)
        np.testing.assert_allclose(fit.covariance[k], sigma**2 * np.linalg.inv(A.T @ A), rtol=1e-9, atol=1e-12)


def test_single_point_cluster_gets_radial_only_velocity_and_covariance():
    phi, sigma, big = 0.7, 0.1, 30.0
    fit = doppler_velocity(np.array([phi]), np.array([-4.0]), np.array([0]), np.array([1]), sigma, big)
    radial = np.array([np.cos(phi), np.sin(phi)])
    tangential = np.array([-np.sin(phi), np.cos(phi)])
    np.testing.assert_allclose(fit.velocity[0], -4.0 * radial, atol=1e-12)  # minimum norm
    cov = fit.covariance[0]
    np.testing.assert_allclose(radial @ cov @ radial, sigma**2, rtol=1e-9)
    np.testing.assert_allclose(tangential @ cov @ tangential, big**2, rtol=1e-9)
    np.testing.assert_allclose(radial @ cov @ tangential, 0.0, atol=1e-9)
    assert fit.rank[0] == 1
    np.linalg.cholesky(cov.astype(np.float32))  # positive definite even in float32


def test_collinear_cluster_is_radial_only_and_noise_free_residuals_do_not_inflate():
    # Two detections on the same line of sight: the tangential part is unobservable.
    fit = doppler_velocity(np.array([0.2, 0.2]), np.array([3.0, 3.0]), np.array([0]), np.array([2]), 0.1, 30.0)
    assert fit.rank[0] == 1
    np.testing.assert_allclose(fit.velocity[0], 3.0 * np.array([np.cos(0.2), np.sin(0.2)]), atol=1e-9)


def test_residual_inflation_raises_the_noise_of_a_cluster_that_fits_badly():
    angles = np.linspace(-0.3, 0.3, 6)
    vr = np.cos(angles) * 5.0 + np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])  # wheel-like spread
    args = (angles, vr, np.array([0]), np.array([6]), 0.1, 30.0)
    plain = doppler_velocity(*args, inflate_with_residuals=False)
    inflated = doppler_velocity(*args)
    ratio = inflated.covariance[0, 0, 0] / plain.covariance[0, 0, 0]
    np.testing.assert_allclose(ratio, plain.residual_rms[0] ** 2 / 0.1**2, rtol=1e-9)
    assert ratio > 50


def test_narrow_cluster_does_not_trust_an_amplified_tangential_velocity():
    # Three detections 0.5 degrees apart: the tangential direction's least-squares std is
    # ~80x the Doppler noise (8 m/s), so a 1 m/s micro-Doppler error throws it by ~60 m/s.
    angles = 0.3 + np.radians([-0.5, 0.0, 0.5])
    truth = np.array([8.0, 3.0])
    vr = np.cos(angles) * truth[0] + np.sin(angles) * truth[1] + np.array([1.0, 0.0, 0.0])
    args = (angles, vr, np.array([0]), np.array([3]), 0.1, 30.0)
    trusting = doppler_velocity(*args, inflate_with_residuals=False)
    assert trusting.rank[0] == 2 and np.linalg.norm(trusting.velocity[0] - truth) > 30  # the wild answer
    fit = doppler_velocity(*args, inflate_with_residuals=False, observable_std=5.0)
    assert fit.rank[0] == 1  # tangential left out: the minimum-norm, radial-only answer
    radial = np.array([np.cos(0.3), np.sin(0.3)])
    tangential = np.array([-np.sin(0.3), np.cos(0.3)])
    assert abs((fit.velocity[0] - truth) @ radial) < 0.5
    # The Huber weights tilt the eigenbasis by a hair off the exact tangent.
    np.testing.assert_allclose(tangential @ fit.covariance[0] @ tangential, 30.0**2, rtol=1e-4)
