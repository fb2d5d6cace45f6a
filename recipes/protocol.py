"""The study's protocol: its splits, presets and rows (the estimators under study, in report order).

Example:
    >>> from recipes.protocol import PRESETS, estimators
    >>> PRESETS["default"].seeds, list(estimators(seed=1000))[:3]
    (3, ['Measurement', 'KalmanNet', 'IMM'])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from estimators import (IMM, ConstantAcceleration, ConstantTurn, ConstantVelocity, KalmanFilter, KalmanNet, OracleFilter,
                        RadarDetection, UnscentedKalmanFilter, VisibleFace, VisibleFaceDetection)
from estimators.baseline import MeasurementBaseline
from estimators.imm import DEFAULT_TURN_RATE

SCENES = ("eight", "follow")
# The evaluation sets, in report order. Table I is the held-out test split against centroid
# targets (as the paper could have it); "test" is the same windows against the true centre,
# where consistency can be measured; the drives are continuous tracks (as the paper shows
# them) and, beside them, the K-step windows the filters restart on. The validation split
# (early stopping) is evaluated too, against both targets, but concludes nothing.
HELD_OUT_CENTROID, HELD_OUT, CALIBRATION = "test_centroid", "test", "calibration"
SELECTION_CENTROID, SELECTION = "validation_centroid", "validation"
CONTINUOUS = {scene: f"{scene}_continuous" for scene in SCENES}
# Converted with their short tracks and tails padded (``pad_splits``): what is evaluated on
# keeps at least 95% of its clusters (metrics.json: data.clusters_kept); train and validation
# are whole K-step windows.
PADDED_SPLITS = (HELD_OUT, *SCENES)
INIT_SEED_OFFSET = 1000  # data seed s: initialisation and training seed 1000 + s
# The filters on the raw detections (RadarDetection; the others take the Cartesian pre-fit).
DETECTION_ROWS = ("IMM (raw detections)", "CA EKF (raw detections)", "CA UKF (visible face, raw detections)")
VISIBLE_FACE_ROW = "IMM (visible face)"
VISIBLE_FACE_DETECTIONS_ROW = DETECTION_ROWS[2]
VISIBLE_FACE_ROWS = (VISIBLE_FACE_ROW, VISIBLE_FACE_DETECTIONS_ROW)
# Windows per evaluation rollout, by measurement form: the filters on raw detections run the
# torch step, whose cost is per step, so they take many windows at once (windows are independent).
EVALUATION_WINDOWS = {"cartesian": 512, "detections": 1024}
# The filters whose consistency the calibration control checks (the others: see the report).
CALIBRATED = ("Measurement", "CA Kalman filter", "IMM", "IMM (tuned)", "Oracle", *DETECTION_ROWS, VISIBLE_FACE_ROW)


@dataclass(frozen=True)
class StudyPreset:
    """Sizes of one study run."""

    simulation: str  # datamodules.simulate preset
    window: int  # K
    batch_size: int
    kalmannet_epochs: int  # at most; early stopping on the validation loss
    imm_epochs: int  # at most, for the tuned IMM
    patience: int  # epochs without a better validation loss before training stops
    imm_batch_size: int  # the tuned IMM's batches
    seeds: int  # seeds run (each its own simulated world and initialisation), unless --seeds says
    # The fewest steps of a padded tail window of the test split and the drives (a track with
    # fewer steps in all is dropped): 3 keeps over 99% of their clusters.
    min_tail: int = 3
    learning_rate: float = 1e-3
    # Adam moves each log-noise and transition logit by about this much a step; at 2e-2 the
    # tuned IMM's validation loss still fell linearly after 30 epochs of 3 steps.
    imm_learning_rate: float = 0.1
    # The tuned IMM's turn rates (rad/s) take steps of their own size (EstimatorTask's
    # parameter_learning_rates): at 0.1 their three seeds' learned rates spread over 0.09-1.5.
    imm_turn_rate_learning_rate: float = 0.01


# default's patience 3, at most 30 epochs; no run reaches 30 (measured, best epoch from 0 / epochs
# run, seeds 0-2: KalmanNet 5/9, 7/11, 10/14; IMM (tuned) 20/24, 9/13, 7/11; KalmanNet (centre
# targets) 3/7, 1/5, 19/23: its seed 1's best epoch lies in the first third of its run).
PRESETS = {
    "smoke": StudyPreset("smoke", window=100, batch_size=8, kalmannet_epochs=2, imm_epochs=2, patience=1, imm_batch_size=16,
                         seeds=2),
    "default": StudyPreset("default", window=100, batch_size=32, kalmannet_epochs=30, imm_epochs=30, patience=3,
                           imm_batch_size=32, seeds=3),
    "paper": StudyPreset("paper", window=100, batch_size=32, kalmannet_epochs=100, imm_epochs=50, patience=4,
                         imm_batch_size=32, seeds=3),
}


@dataclass
class Row:
    """One estimator of the study: how it is made and what it is trained on (if at all)."""

    estimator: torch.nn.Module
    trained_on: str | None = None  # "centroid" or "ground_truth" targets; None: not trained
    needs_truth: bool = False  # reads the true acceleration (only simulated data have it)
    measurement: str = "cartesian"  # what it is fed: the Cartesian pre-fit or the raw "detections"
    # Its R's position block rescaled by a factor fitted on each seed's training split against
    # the true centre (recipes/noise_fit.py): for a model that predicts where on the object the
    # point lies, whose spread is less than the converter's white offset term.
    fit_position_noise: bool = False
    # Its IMM's turn modes at the turn rate chosen on each seed's validation split among the
    # training split's yaw-rate quantiles (recipes/motion_fit.py), instead of the default.
    fit_turn_rate: bool = False


def _imm(learnable: bool, measurement=None) -> IMM:
    # Learnable: the noise, the Markov matrix and the turn rates (from the default's ±0.35 rad/s).
    models = [ConstantVelocity(0.5, learnable=learnable), ConstantAcceleration(0.5, learnable=learnable),
              *(ConstantTurn(sign * DEFAULT_TURN_RATE, 0.5, learnable=learnable, learnable_turn_rate=learnable) for sign in (1, -1))]
    return IMM(models=models, learnable_transition=learnable, measurement=measurement)


def estimators(seed: int) -> dict[str, Row]:
    """The estimators under study, in report order; ``seed`` (the initialisation seed) draws
    KalmanNet's initial weights."""
    torch.manual_seed(seed)  # KalmanNet's initial weights
    return {
        "Measurement": Row(MeasurementBaseline()),
        "KalmanNet": Row(KalmanNet(), trained_on="centroid"),
        "IMM": Row(_imm(False)),
        "CA Kalman filter": Row(KalmanFilter(ConstantAcceleration(0.5))),
        # Tuned against the true centre: against centroid targets (which the measurement all but
        # equals) the noise grows without bound and the IMM learns to follow the measurement.
        "IMM (tuned)": Row(_imm(True), trained_on="ground_truth"),
        "Oracle": Row(OracleFilter(), needs_truth=True),
        "KalmanNet (centre targets)": Row(KalmanNet(), trained_on="ground_truth"),
        # The same models without the converter's pre-fit: each selected detection an EKF update.
        DETECTION_ROWS[0]: Row(_imm(False, RadarDetection()), measurement="detections"),
        DETECTION_ROWS[1]: Row(KalmanFilter(ConstantAcceleration(0.5), RadarDetection()), measurement="detections"),
        # The untuned IMM with the visible-face model of a car's nominal size (4.5 x 1.8 m): the
        # fused point is where the radar sees the car, not its centre.
        VISIBLE_FACE_ROW: Row(_imm(False, VisibleFace(4.5, 1.8)), fit_position_noise=True, fit_turn_rate=True),
        # The same model on the raw detections: each detection seen at the visible point. An
        # unscented filter: the heading comes from a velocity radar sees only radially, and an
        # EKF linearised at a wrong heading diverges (estimators.measurements.VisibleFaceDetection).
        VISIBLE_FACE_DETECTIONS_ROW: Row(UnscentedKalmanFilter(ConstantAcceleration(0.5), VisibleFaceDetection(4.5, 1.8)),
                                         measurement="detections"),
    }
