"""The tracker's logic written in Stone Soup (an independent implementation of the Kalman
equations, the Mahalanobis hypotheses, the 2-D assignment, initiation and deletion), for
the parity test and ``benchmarks/bench_tracking.py --stonesoup``.

Stone Soup's ``MultiTargetTracker`` with a ``MultiMeasurementInitiator`` (confirmed at the
M-th update, its start counted), ``GNNWith2DAssignment`` over a ``DistanceHypothesiser``
(Mahalanobis distance, a miss at the gate's distance), ``KalmanPredictor`` /
``KalmanUpdater`` and ``UpdateTimeStepsDeleter``s; the motion model's ``F(dt)`` and ``Q(dt)``
are kalmanbench's (the comparison is of the trackers, not of two motion models).
"""

from __future__ import annotations

import datetime

import numpy as np
import torch

EPOCH = datetime.datetime(2026, 1, 1)


def transition_model(motion):
    """kalmanbench's ``motion`` (its ``F(dt)``, ``Q(dt)``) as a Stone Soup transition model."""
    from stonesoup.base import Property
    from stonesoup.models.base import TimeVariantModel
    from stonesoup.models.transition.linear import LinearGaussianTransitionModel

    class Transition(LinearGaussianTransitionModel, TimeVariantModel):
        model: object = Property(doc="a kalmanbench motion model")

        @property
        def ndim_state(self):
            return 6

        def _dt(self, time_interval):
            return torch.tensor(time_interval.total_seconds(), dtype=torch.float64)

        def matrix(self, time_interval, **kwargs):
            return self.model.double().transition(self._dt(time_interval)).numpy()

        def covar(self, time_interval, **kwargs):
            return self.model.double().process_noise(self._dt(time_interval)).numpy()

    return Transition(model=motion)


def detection_set(z, R, stamp):
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.types.detection import Detection

    return [Detection(z_j.numpy()[:, None], timestamp=stamp, measurement_model=LinearGaussian(6, (0, 1, 2, 3), R_j.numpy()))
            for z_j, R_j in zip(z.double(), R.double())]


def stone_soup_probabilistic(motion, states, covariances, dt: float, z, R, detection_probability: float,
                             clutter_density: float, gate_probability: float, joint: bool):
    """Stone Soup's JPDA (or PDA) and ``PDAUpdater`` for tracks with Gaussian posteriors
    ``states [N, 6]``, ``covariances [N, 6, 6]`` at time 0 and detections at ``dt``: the
    posterior means ``[N, 6]`` and covariances ``[N, 6, 6]``."""
    from stonesoup.dataassociator.probability import JPDA, PDA
    from stonesoup.hypothesiser.probability import PDAHypothesiser
    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.types.state import GaussianState
    from stonesoup.types.track import Track
    from stonesoup.updater.kalman import KalmanUpdater
    from stonesoup.updater.probability import PDAUpdater

    from stonesoup.models.measurement.linear import LinearGaussian

    predictor = KalmanPredictor(transition_model(motion))
    model = LinearGaussian(6, (0, 1, 2, 3), R[0].double().numpy())  # a missed hypothesis's (every detection has its own)
    hypothesiser = PDAHypothesiser(predictor, KalmanUpdater(measurement_model=model), clutter_spatial_density=clutter_density,
                                   prob_detect=detection_probability, prob_gate=gate_probability)
    tracks = [Track([GaussianState(x.numpy()[:, None], P.numpy(), timestamp=EPOCH)])
              for x, P in zip(states.double(), covariances.double())]
    stamp = EPOCH + datetime.timedelta(seconds=dt)
    hypotheses = (JPDA if joint else PDA)(hypothesiser).associate(set(tracks), set(detection_set(z, R, stamp)), stamp)
    updater = PDAUpdater(measurement_model=model)
    posteriors = [updater.update(hypotheses[track]) for track in tracks]
    return (torch.tensor(np.array([np.asarray(p.state_vector, dtype=float)[:, 0] for p in posteriors])),
            torch.tensor(np.array([np.asarray(p.covar, dtype=float) for p in posteriors])))


def stone_soup_tracker(motion, scans, gate_probability: float, confirm_hits: int, max_misses: int,
                       tentative_misses: int, initial_acceleration_std: float):
    """Stone Soup's tracker over ``scans`` (``(time, z [M, 4], R [M, 4, 4])``, (x, y, vx, vy)
    detections of the 6-D state): an iterator of ``(time, tracks)``."""
    from scipy.stats import chi2
    from stonesoup.dataassociator.neighbour import GNNWith2DAssignment
    from stonesoup.deleter.time import UpdateTimeStepsDeleter
    from stonesoup.hypothesiser.distance import DistanceHypothesiser
    from stonesoup.initiator.simple import MultiMeasurementInitiator
    from stonesoup.measures import Mahalanobis
    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.tracker.simple import MultiTargetTracker
    from stonesoup.types.state import GaussianState
    from stonesoup.updater.kalman import KalmanUpdater

    class Scans:
        def __init__(self, frames):
            self.frames = frames

        def __iter__(self):
            return iter(self.frames)

    frames = []
    for time, z, R in scans:
        stamp = EPOCH + datetime.timedelta(seconds=float(time))
        frames.append((stamp, set(detection_set(z, R, stamp))))
    predictor = KalmanPredictor(transition_model(motion))
    updater = KalmanUpdater(measurement_model=None)
    hypothesiser = DistanceHypothesiser(predictor, updater, measure=Mahalanobis(),
                                        missed_distance=float(np.sqrt(chi2.ppf(gate_probability, 4))))
    associator = GNNWith2DAssignment(hypothesiser)
    prior = GaussianState(np.zeros((6, 1)), np.diag([0, 0, 0, 0, initial_acceleration_std**2, initial_acceleration_std**2]))
    initiator = MultiMeasurementInitiator(prior, measurement_model=None, deleter=UpdateTimeStepsDeleter(tentative_misses),
                                          data_associator=GNNWith2DAssignment(hypothesiser), updater=updater,
                                          min_points=confirm_hits)
    return iter(MultiTargetTracker(initiator=initiator, deleter=UpdateTimeStepsDeleter(max_misses), detector=Scans(frames),
                                   data_associator=associator, updater=updater))


def positions(tracks) -> torch.Tensor:
    """``[n, 2]``: each Stone Soup track's last position."""
    if not tracks:
        return torch.zeros(0, 2, dtype=torch.float64)
    return torch.tensor(np.array([np.asarray(t.state_vector, dtype=float)[:2, 0] for t in tracks]))
