"""Ready-made offline scenarios: the paper's drone flight and a coupled ARX plant.

Drone flight (our definition; the paper does not give its waypoints): four waypoints
``(x m, y m, z m, yaw rad)`` held 12 s each, starting at rest at the origin, T = 66 ms,
MIMO-APC with the paper's fixed model (eqs. 43-47), Np = 4, a first-order driver with
``tau = 0.3 s`` per axis and commands limited to ``[-1, 1]``.
"""

from __future__ import annotations

import numpy as np

from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
)
from plant_emulators.models import DRONE_SAMPLE_TIME, DroneModel, paper_drone_arx
from plant_emulators.models.arx_plant import ArxPlant, demo_arx_plant

__all__ = ["DRONE_WAYPOINTS", "arx_scenario", "drone_scenario"]

DRONE_WAYPOINTS = np.array(
    [
        [1.0, 1.0, 1.0, 0.5],
        [2.0, -1.0, 1.5, 0.0],
        [0.0, 0.0, 0.5, -0.5],
        [-1.0, 2.0, 1.0, 1.0],
    ]
)
"""The four waypoints ``(x, y, z, yaw)`` of our drone flight, in m and rad."""

DRONE_SEGMENT_S = 12.0


def drone_scenario(
    tau: float = 0.3, adaptation: AdaptationSettings | None = None
) -> tuple[MimoApc, DroneModel, np.ndarray]:
    """Controller, plant and setpoint schedule of the drone flight.

    Returns
    -------
    controller : MimoApc
    plant : DroneModel
    setpoints : ndarray, shape (N, 4)
    """
    T = DRONE_SAMPLE_TIME
    A, B = paper_drone_arx()
    controller = MimoApc(
        ArxModel(A, B),
        horizon=4,
        sample_time=T,
        driver=DriverBlock.first_order(tau, T, 4, outputs=4),
        limits=ActuatorLimits(-1.0, 1.0, size=4),
        adaptation=adaptation,
    )
    per = round(DRONE_SEGMENT_S / T)
    setpoints = np.repeat(DRONE_WAYPOINTS, per, axis=0)
    return controller, DroneModel(), setpoints


def arx_scenario(noise_std: float = 0.01, seed: int = 1) -> tuple[MimoApc, ArxPlant, np.ndarray]:
    """Adaptive control of a coupled 2x2 ARX plant from a 30 %-wrong prior model.

    The plant is :func:`~plant_emulators.models.arx_plant.demo_arx_plant` (outputs at
    rest at (2, 1), measurement noise ``noise_std``); the prior has input gains 30 % too
    high; the controller adapts with forgetting 0.995 and covariance reset at a prediction
    error of 0.3, offset-free by the default increments form (the bias regressor needs
    the estimator to learn the offset, which the noise gate rightly refuses on this noise:
    final error 0.08 V against 0.002 V). Setpoints step on both outputs every 60 s.
    Measured: y1's first step overshoots 48 % with the default noise filter and the
    30 %-wrong gain (3 % with ``noise_filter_s=0``, which chatters on the noise instead).
    """
    plant = demo_arx_plant(noise_std=noise_std, seed=seed)
    prior = ArxModel(plant.A, plant.B * 1.3)
    T = plant.sample_time or 1.0
    controller = MimoApc(
        prior,
        horizon=4,
        sample_time=T,
        driver=DriverBlock.first_order(3.0, T, 4, outputs=2),
        limits=ActuatorLimits(-5.0, 5.0, rate_max=2.0, size=2),
        adaptation=AdaptationSettings(
            forgetting=0.995, p0=10.0, reset_threshold=0.3, dead_zone=2 * noise_std
        ),
        y0=plant.outputs(),
    )
    steps = np.array([[2.0, 1.0], [4.0, 1.0], [4.0, 3.0], [1.0, 2.0], [2.0, 1.0]])
    setpoints = np.repeat(steps, 60, axis=0)
    return controller, plant, setpoints
