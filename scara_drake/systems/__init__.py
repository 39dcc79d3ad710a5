"""The project's Drake LeafSystems, one concept per module."""

from scara_drake.systems.baselines import (
    ComputedTorqueController,
    HeldTorqueController,
    LqrController,
    PdGravityController,
)
from scara_drake.systems.flatness_controller import FlatnessController
from scara_drake.systems.hinf_controller import NonlinearHinfController, default_hinf_weights
from scara_drake.systems.hinf_kalman_filter import HinfKalmanFilter
from scara_drake.systems.reference_source import ReferenceSource
from scara_drake.systems.sensor import PositionSensor

__all__ = [
    "ComputedTorqueController",
    "FlatnessController",
    "HeldTorqueController",
    "HinfKalmanFilter",
    "LqrController",
    "NonlinearHinfController",
    "PdGravityController",
    "PositionSensor",
    "ReferenceSource",
    "default_hinf_weights",
]
