"""Multi-target errors of a scan: GOSPA and OSPA, with cut-off ``c`` and order ``p``.

For truth ``X`` (``n`` points) and estimates ``Y`` (``m`` points) with base distance ``d``
(Euclidean over the columns given, e.g. the position):

* GOSPA (Rahmathullah, García-Fernández & Svensson, 2017), with ``α = 2``:
  ``GOSPA = [min_γ Σ_{(i,j)∈γ} d(xᵢ, yⱼ)^p + c^p/2 (n + m − 2|γ|)]^{1/p}`` over assignments ``γ``
  of pairs closer than ``c``: each pair's localisation error, ``c^p/2`` per missed truth and
  per false estimate.
* OSPA (Schuhmacher, Vo & Vo, 2008): with ``n ≤ m`` (else swap),
  ``OSPA = [(min_π Σᵢ min(d, c)^p + c^p (m − n)) / m]^{1/p}``; 0 for two empty sets, ``c`` for
  one.

Both minimise ``Σ min(d, c)^p`` over assignments (``scipy.optimize.linear_sum_assignment``).

Example:
    >>> import torch
    >>> truth = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
    >>> estimates = torch.tensor([[1.0, 0.0]])
    >>> result = gospa(truth, estimates, c=5.0, p=2)
    >>> round(result["gospa"], 4), result["missed"], result["false"]   # √(1 + 25/2): one localised, one missed
    (3.6742, 1, 0)
    >>> round(ospa(truth, estimates, c=5.0, p=2), 4)                   # √((1 + 25)/2)
    3.6056
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def _checked(name: str, points: Tensor) -> np.ndarray:
    if points.ndim != 2 or not bool(torch.isfinite(points).all()):
        raise ValueError(f"{name}: expected finite points [n, d], got shape {tuple(points.shape)}")
    return points.detach().double().cpu().numpy()


def _cut_costs(truth: Tensor, estimates: Tensor, c: float, p: float, who: str):
    """``min(d, c)^p`` of every pair and its optimal assignment (rows, columns)."""
    from scipy.optimize import linear_sum_assignment

    if not (math.isfinite(c) and c > 0 and math.isfinite(p) and p >= 1):
        raise ValueError(f"{who}: expected a cut-off c > 0 and an order p >= 1, got c={c!r}, p={p!r}")
    x, y = _checked(f"{who}: truth", truth), _checked(f"{who}: estimates", estimates)
    if len(x) and len(y) and x.shape[1] != y.shape[1]:
        raise ValueError(f"{who}: truth has {x.shape[1]} columns, estimates {y.shape[1]}")
    distance = np.sqrt(((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)) if len(x) and len(y) else np.zeros((len(x), len(y)))
    cost = np.minimum(distance, c) ** p
    rows, columns = linear_sum_assignment(cost) if cost.size else (np.zeros(0, int), np.zeros(0, int))
    return distance, cost, rows, columns


def gospa(truth: Tensor, estimates: Tensor, c: float, p: float = 2.0) -> dict:
    """GOSPA (``α = 2``) of one scan: ``gospa``, and its parts: ``localisation`` (the assigned
    pairs' ``Σ d^p``), ``missed`` and ``false`` (counts; each costs ``c^p/2``), ``assigned``."""
    distance, _, rows, columns = _cut_costs(truth, estimates, c, p, "gospa")
    close = distance[rows, columns] < c
    localisation = float((distance[rows[close], columns[close]] ** p).sum())
    assigned = int(close.sum())
    missed, false = len(truth) - assigned, len(estimates) - assigned
    total = localisation + c**p / 2 * (missed + false)
    return {"gospa": total ** (1 / p), "localisation": localisation, "missed": missed, "false": false,
            "assigned": assigned}


def ospa(truth: Tensor, estimates: Tensor, c: float, p: float = 2.0) -> float:
    """OSPA of one scan (module docstring)."""
    _, cost, rows, columns = _cut_costs(truth, estimates, c, p, "ospa")
    n, m = sorted((len(truth), len(estimates)))
    if m == 0:
        return 0.0
    return ((float(cost[rows, columns].sum()) + c**p * (m - n)) / m) ** (1 / p)
