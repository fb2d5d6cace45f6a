"""Global nearest neighbour: the assignment of detections to tracks of least total cost.

Each track takes at most one detection and each detection at most one track, among the
pairs the gate holds, minimising the sum of their squared Mahalanobis distances (the gate's
``d²``; pass ``cost=`` for another, e.g. ``d² + log det S``). The gate graph falls apart into
connected components (tracks that share no candidate detection never compete), and each is
solved on its own with the Jonker-Volgenant algorithm (``scipy.optimize.linear_sum_assignment``,
the tracking extra's dependency): the whole problem is never a dense N x M matrix.

Example:
    >>> import torch
    >>> from tracking.gating import Gate
    >>> pairs = Gate(track=torch.tensor([0, 0, 1]), detection=torch.tensor([0, 1, 0]),
    ...              distance=torch.tensor([1.0, 2.0, 0.5]), predicted=torch.zeros(3, 2),
    ...              innovation_covariance=torch.eye(2).expand(3, 2, 2), threshold=9.21)
    >>> gnn(pairs, n_tracks=3, n_detections=2).tolist()   # 0 -> 1 and 1 -> 0 (2.5) beat 0 -> 0 alone (1.0 + a miss)
    [1, 0, -1]
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from tracking.gating import Gate


def gnn(pairs: Gate, n_tracks: int, n_detections: int, cost: Tensor | None = None,
        miss_cost: float | None = None) -> Tensor:
    """``[n_tracks]`` long: the detection each track is assigned, or -1.

    Every gated pair may be assigned. Without ``miss_cost``, as many pairs as possible are
    made first, then the total cost is least. With it, a track may also stay unassigned at
    that cost, and the total is least (Stone Soup's ``GNNWith2DAssignment``: pass the pairs'
    Mahalanobis distances ``√d²`` as ``cost`` and the gate's ``√γ`` as ``miss_cost``).
    """
    from scipy.optimize import linear_sum_assignment

    assignment = np.full(n_tracks, -1, dtype=np.int64)
    if len(pairs.track) == 0:
        return torch.as_tensor(assignment, device=pairs.track.device)
    track, detection = pairs.track.cpu().numpy(), pairs.detection.cpu().numpy()
    values = (pairs.distance if cost is None else cost).detach().double().cpu().numpy()
    if len(values) != len(track) or not np.isfinite(values).all():
        raise ValueError(f"gnn: cost must be one finite number per gated pair ({len(track)}), got {len(values)}")
    pair_label = pairs.components(n_tracks, n_detections)[track]
    order = np.argsort(pair_label, kind="stable")
    bounds = np.flatnonzero(np.diff(pair_label[order])) + 1
    # An assignment's every pair saves this much, so the most pairs come first, then the least cost.
    bonus = 2.0 * (np.abs(values).max() + 1.0) * max(n_tracks, 1)
    for group in np.split(order, bounds):
        if len(group) == 1:  # one candidate pair: nothing to compete for
            if miss_cost is None or values[group[0]] < miss_cost:
                assignment[track[group[0]]] = detection[group[0]]
            continue
        rows, row_index = np.unique(track[group], return_inverse=True)
        columns, column_index = np.unique(detection[group], return_inverse=True)
        if miss_cost is None:
            matrix = np.full((len(rows), len(columns)), bonus)  # an ungated cell: never better than no pair
            matrix[row_index, column_index] = values[group] - bonus
            chosen_rows, chosen_columns = linear_sum_assignment(matrix)
            gated = matrix[chosen_rows, chosen_columns] < 0
        else:  # one column per track for its miss; an ungated cell is never chosen over it
            matrix = np.full((len(rows), len(columns) + len(rows)), np.inf)
            matrix[row_index, column_index] = values[group]
            matrix[np.arange(len(rows)), len(columns) + np.arange(len(rows))] = miss_cost
            chosen_rows, chosen_columns = linear_sum_assignment(matrix)
            gated = chosen_columns < len(columns)
        assignment[rows[chosen_rows[gated]]] = columns[chosen_columns[gated]]
    return torch.as_tensor(assignment, device=pairs.track.device)
