"""Plant models (numpy/scipy only): pure ``step(u, dt) -> y`` simulators."""

from .base import ModelError, PlantModel
from .drone import (
    DRONE_SAMPLE_TIME,
    DRONE_TRANSFER_FUNCTIONS,
    DroneModel,
    DroneTransferFunction,
    paper_drone_arx,
)
from .quadtank import (
    QUADTANK_PARAMETER_SETS,
    QuadTankModel,
    QuadTankParams,
    derivatives,
    equilibrium,
    is_minimum_phase,
    linearize,
    load_params,
    time_constants,
    transfer_function_matrix,
    transmission_zeros,
)

__all__ = [
    "DRONE_SAMPLE_TIME",
    "DRONE_TRANSFER_FUNCTIONS",
    "QUADTANK_PARAMETER_SETS",
    "DroneModel",
    "DroneTransferFunction",
    "ModelError",
    "PlantModel",
    "QuadTankModel",
    "QuadTankParams",
    "derivatives",
    "equilibrium",
    "is_minimum_phase",
    "linearize",
    "load_params",
    "paper_drone_arx",
    "time_constants",
    "transfer_function_matrix",
    "transmission_zeros",
]
