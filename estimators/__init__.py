"""Interchangeable state estimators sharing one tensordict schema (see estimators.keys)."""

from estimators import backends, config, dense, equations, keys
from estimators.base import Estimator
from estimators.imm import IMM
from estimators.kalman import KalmanFilter, UnscentedKalmanFilter
from estimators.measurements import (MeasurementModel, Position, PositionVelocity, RadarDetection, VisibleFace,
                                     VisibleFaceDetection)
from estimators.kalmannet import KalmanNet
from estimators.oracle import OracleFilter
from estimators.motion import ConstantAcceleration, ConstantTurn, ConstantVelocity, MotionModel
from estimators.rollout import rollout
from estimators.equations import SigmaPoints

__all__ = [
    "IMM",
    "ConstantAcceleration",
    "ConstantTurn",
    "ConstantVelocity",
    "Estimator",
    "KalmanFilter",
    "KalmanNet",
    "MeasurementModel",
    "MotionModel",
    "OracleFilter",
    "Position",
    "PositionVelocity",
    "RadarDetection",
    "VisibleFace",
    "VisibleFaceDetection",
    "SigmaPoints",
    "UnscentedKalmanFilter",
    "config",
    "dense",
    "keys",
    "rollout",
    "equations",
]
