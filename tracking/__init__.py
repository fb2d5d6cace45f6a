"""Multi-target tracking on the estimators: predict once, gate, associate, score.

* :func:`~tracking.gating.predict_tracks`: every track's prior for a scan (a Kalman filter's,
  or an IMM's mixed and predicted modes), computed once.
* :func:`~tracking.gating.gate`: the candidate (track, detection) pairs inside a chi-square
  gate, with each pair's predicted measurement and innovation covariance (for an IMM, the
  moment-matched mixture), after a coarse grid pre-gate that keeps the work near O(N + M).
* :func:`~tracking.association.gnn`: global nearest neighbour, an optimal assignment per
  connected component of the gate graph.
* :func:`~tracking.updates.update_tracks`: each track updated from that prior with the detection
  it was assigned (the filter's own ``update``, no second prediction); :func:`~tracking.updates.start_tracks`.
* :func:`~tracking.probabilistic.probabilistic_update`: PDA and JPDA, for the KF and the IMM.
* :class:`~tracking.tracker.Tracker`: the scan loop with M-of-N confirmation, deletion after
  misses, births from unassigned detections and stable ids.
* :func:`~tracking.metrics.gospa` and :func:`~tracking.metrics.ospa`: the multi-target errors.

Example:
    >>> import torch
    >>> from estimators import KalmanFilter
    >>> from tracking import gate, gnn, predict_tracks
    >>> state = {("posterior", "state"): torch.tensor([[0.0, 0, 1, 0, 0, 0], [50.0, 0, 0, 1, 0, 0]]),
    ...          ("posterior", "covariance"): torch.eye(6).expand(2, 6, 6)}
    >>> kf = KalmanFilter()
    >>> prediction = predict_tracks(kf, state, torch.tensor(1.0))
    >>> z = torch.tensor([[50.2, 1.1, 0.0, 1.0], [1.1, 0.0, 1.0, 0.0], [200.0, 0, 0, 0]])
    >>> pairs = gate(kf, prediction, z, torch.eye(4).expand(3, 4, 4))
    >>> gnn(pairs, n_tracks=2, n_detections=3).tolist()   # track 0 takes detection 1, track 1 detection 0
    [1, 0]
"""

from tracking.association import gnn
from tracking.gating import Gate, gate, predict_tracks
from tracking.metrics import gospa, ospa
from tracking.probabilistic import probabilistic_update
from tracking.tracker import Tracker, Tracks
from tracking.updates import start_tracks, update_tracks

__all__ = ["Gate", "Tracker", "Tracks", "gate", "gnn", "gospa", "ospa", "predict_tracks", "probabilistic_update",
           "start_tracks", "update_tracks"]
