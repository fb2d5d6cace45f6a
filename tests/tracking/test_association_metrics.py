"""GNN, GOSPA and OSPA against brute-force enumeration on small random cases (an independent
implementation: every matching or permutation tried), and against analytic values."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from tracking import gnn, gospa, ospa
from tracking.gating import Gate


def _matchings(pairs: list[tuple[int, int]]):
    """Every set of pairs in which no track and no detection repeats."""
    for size in range(len(pairs) + 1):
        for chosen in itertools.combinations(pairs, size):
            tracks, detections = [t for t, _ in chosen], [d for _, d in chosen]
            if len(set(tracks)) == size and len(set(detections)) == size:
                yield chosen


@pytest.mark.parametrize("seed", range(20))
def test_gnn_is_the_largest_matching_of_least_cost(seed):
    generator = torch.Generator().manual_seed(seed)
    n_tracks, n_detections = 4, 5
    gated = torch.rand(n_tracks, n_detections, generator=generator) < 0.45
    track, detection = torch.nonzero(gated, as_tuple=True)
    distance = torch.rand(len(track), generator=generator) * 9
    pairs = Gate(track, detection, distance, torch.zeros(len(track), 2), torch.eye(2).expand(len(track), 2, 2), 9.21)
    assignment = gnn(pairs, n_tracks, n_detections)
    cost = {(int(t), int(d)): float(c) for t, d, c in zip(track, detection, distance)}
    best = min(_matchings(list(cost)), key=lambda m: (-len(m), sum(cost[p] for p in m)))
    chosen = [(t, int(d)) for t, d in enumerate(assignment) if d >= 0]
    assert len(chosen) == len(best)
    assert sum(cost[p] for p in chosen) == pytest.approx(sum(cost[p] for p in best))
    assert len({d for _, d in chosen}) == len(chosen)  # a detection goes to one track at most


@pytest.mark.parametrize("seed", range(20))
def test_gnn_with_a_miss_cost_is_the_least_total_cost(seed):
    generator = torch.Generator().manual_seed(50 + seed)
    n_tracks, n_detections, miss = 4, 4, 2.0
    gated = torch.rand(n_tracks, n_detections, generator=generator) < 0.6
    track, detection = torch.nonzero(gated, as_tuple=True)
    distance = torch.rand(len(track), generator=generator) * 3
    pairs = Gate(track, detection, distance, torch.zeros(len(track), 2), torch.eye(2).expand(len(track), 2, 2), 9.0)
    assignment = gnn(pairs, n_tracks, n_detections, miss_cost=miss)
    cost = {(int(t), int(d)): float(c) for t, d, c in zip(track, detection, distance)}
    total = lambda m: sum(cost[p] for p in m) + miss * (n_tracks - len(m))  # noqa: E731
    best = min(total(m) for m in _matchings(list(cost)))
    chosen = [(t, int(d)) for t, d in enumerate(assignment) if d >= 0]
    assert total(chosen) == pytest.approx(best)


def _brute_gospa(x, y, c, p):
    best = math.inf
    for size in range(min(len(x), len(y)) + 1):
        for rows in itertools.combinations(range(len(x)), size):
            for columns in itertools.permutations(range(len(y)), size):
                distances = [float(torch.linalg.vector_norm(x[i] - y[j])) for i, j in zip(rows, columns)]
                if any(d >= c for d in distances):
                    continue
                best = min(best, sum(d**p for d in distances) + c**p / 2 * (len(x) + len(y) - 2 * size))
    return best ** (1 / p)


def _brute_ospa(x, y, c, p):
    if len(x) > len(y):
        x, y = y, x
    n, m = len(x), len(y)
    if m == 0:
        return 0.0
    best = min(sum(min(float(torch.linalg.vector_norm(x[i] - y[j])), c) ** p for i, j in enumerate(columns))
               for columns in itertools.permutations(range(m), n))
    return ((best + c**p * (m - n)) / m) ** (1 / p)


@pytest.mark.parametrize("seed", range(15))
def test_gospa_and_ospa_equal_enumeration(seed):
    generator = torch.Generator().manual_seed(100 + seed)
    n, m = (int(v) for v in torch.randint(0, 5, (2,), generator=generator))
    x, y = torch.rand(n, 2, generator=generator) * 10, torch.rand(m, 2, generator=generator) * 10
    c, p = [(3.0, 1.0), (5.0, 2.0), (2.0, 3.0)][seed % 3]
    result = gospa(x, y, c, p)
    assert result["gospa"] == pytest.approx(_brute_gospa(x, y, c, p), rel=1e-6)
    assert result["missed"] == n - result["assigned"] and result["false"] == m - result["assigned"]
    assert ospa(x, y, c, p) == pytest.approx(_brute_ospa(x, y, c, p), rel=1e-6)


def test_analytic_cases():
    empty, three = torch.zeros(0, 2), torch.tensor([[0.0, 0], [10, 0], [20, 0]])
    assert gospa(empty, empty, 5.0)["gospa"] == 0.0 and ospa(empty, empty, 5.0) == 0.0
    assert gospa(three, empty, 5.0)["gospa"] == pytest.approx(math.sqrt(3 * 25 / 2))  # every truth missed
    assert ospa(empty, three, 5.0) == pytest.approx(5.0)  # OSPA of one empty set is c
    shifted = three + torch.tensor([0.0, 1.0])
    assert gospa(three, shifted, 5.0)["gospa"] == pytest.approx(math.sqrt(3.0))
    with pytest.raises(ValueError, match="cut-off c > 0 and an order p >= 1"):
        gospa(three, three, 0.0)
    with pytest.raises(ValueError, match="estimates: expected finite points"):
        ospa(three, torch.full((1, 2), float("nan")), 5.0)
