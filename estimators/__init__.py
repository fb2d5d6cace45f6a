"""Interchangeable state estimators sharing one tensordict schema (see estimators.keys)."""

from estimators import backends, dense, keys
from estimators.base import Estimator
from estimators.imm import IMM
from estimators.kalman import KalmanFilter
from estimators.kalmannet import KalmanNet
from estimators.oracle import OracleFilter
from estimators.motion import ConstantAcceleration, ConstantTurn, ConstantVelocity, MotionModel
from estimators.rollout import rollout

__all__ = [
    "IMM",
    "ConstantAcceleration",
    "ConstantTurn",
    "ConstantVelocity",
    "Estimator",
    "KalmanFilter",
    "KalmanNet",
    "MotionModel",
    "OracleFilter",
    "dense",
    "keys",
    "rollout",
]
