"""Plant models (numpy/scipy only): pure ``step(u, dt) -> y`` simulators."""

from .base import ModelError, PlantModel
from .drone import (
    DRONE_SAMPLE_TIME,
    DRONE_TRANSFER_FUNCTIONS,
    DroneModel,
    DroneTransferFunction,
    paper_drone_arx,
)

__all__ = [
    "DRONE_SAMPLE_TIME",
    "DRONE_TRANSFER_FUNCTIONS",
    "DroneModel",
    "DroneTransferFunction",
    "ModelError",
    "PlantModel",
    "paper_drone_arx",
]
