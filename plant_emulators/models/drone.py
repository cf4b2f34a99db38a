"""Linear quadrotor (AR.Drone) model of the MIMO-APC paper, eqs. (39)-(42).

Four decoupled discrete transfer functions at ``T = 66 ms`` from the normalised commands
``(u_x, u_y, u_z, u_yaw)`` in ``[-1, 1]`` to the position ``x, y`` (m), the altitude ``z``
(m) and the heading ``yaw`` (rad)::

    H(q^-1) = (b1 q^-1 + b2 q^-2) / (1 + a1 q^-1 + a2 q^-2)

The model starts at rest at the origin (all outputs and past commands zero), which is an
equilibrium for zero commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import ModelError

__all__ = [
    "DRONE_SAMPLE_TIME",
    "DRONE_TRANSFER_FUNCTIONS",
    "DroneModel",
    "DroneTransferFunction",
    "paper_drone_arx",
]

DRONE_SAMPLE_TIME = 0.066
"""Sampling time of eqs. (39)-(42), in seconds."""


@dataclass(frozen=True)
class DroneTransferFunction:
    """One axis: ``y(k) = -a1 y(k-1) - a2 y(k-2) + b1 u(k-1) + b2 u(k-2)``."""

    name: str
    unit: str
    b1: float
    b2: float
    a1: float
    a2: float


DRONE_TRANSFER_FUNCTIONS: tuple[DroneTransferFunction, ...] = (
    DroneTransferFunction("x", "m", 0.01477, 0.01446, -1.939, 0.9391),  # eq. (39)
    DroneTransferFunction("y", "m", 0.01477, 0.01446, -1.939, 0.9391),  # eq. (40)
    DroneTransferFunction("z", "m", 0.00621, 0.005644, -1.751, 0.7505),  # eq. (41)
    DroneTransferFunction("yaw", "rad", 0.1137, 0.05722, -1.119, 0.119),  # eq. (42)
)


def paper_drone_arx() -> tuple[np.ndarray, np.ndarray]:
    """Return the fixed MIMO-ARX model the paper's controller uses, eqs. (43)-(47).

    Returns
    -------
    A : ndarray, shape (2, 4, 4)
        ``A[i-1]`` is the paper's ``A_i`` (rounded to four decimals as printed).
    B : ndarray, shape (2, 4, 4)
        ``B[i-1]`` is the paper's ``B_i``.
    """
    A = np.zeros((2, 4, 4))
    B = np.zeros((2, 4, 4))
    A[0] = np.diag([1.9390, 1.9390, 1.7510, 1.1190])
    A[1] = np.diag([-0.9391, -0.9391, -0.7505, -0.1190])
    B[0] = np.diag([0.0148, 0.0148, 0.0062, 0.1137])
    B[1] = np.diag([0.0145, 0.0145, 0.0056, 0.0572])
    return A, B


class DroneModel:
    """The four difference equations of eqs. (39)-(42), commands clamped to ``[-1, 1]``.

    Parameters
    ----------
    transfer_functions : sequence of DroneTransferFunction, optional
        Defaults to the paper's four axes.
    """

    sample_time: float | None = DRONE_SAMPLE_TIME
    input_names = ("u_x", "u_y", "u_z", "u_yaw")
    output_names = ("x", "y", "z", "yaw")
    u_min = -1.0
    u_max = 1.0

    def __init__(
        self, transfer_functions: tuple[DroneTransferFunction, ...] = DRONE_TRANSFER_FUNCTIONS
    ) -> None:
        if len(transfer_functions) != 4:
            raise ModelError(f"the drone has 4 axes, got {len(transfer_functions)}")
        self.transfer_functions = tuple(transfer_functions)
        self._a = np.array([[tf.a1, tf.a2] for tf in transfer_functions])  # (4, 2)
        self._b = np.array([[tf.b1, tf.b2] for tf in transfer_functions])  # (4, 2)
        self.reset()

    def reset(self) -> None:
        """Return to rest at the origin, time zero."""
        self._y = np.zeros((2, 4))  # y(k), y(k-1)
        self._u = np.zeros((2, 4))  # u(k-1), u(k-2)
        self.time = 0.0
        self.saturated = np.zeros(4, dtype=bool)

    def outputs(self) -> np.ndarray:
        """Return ``(x, y, z, yaw)`` now, shape ``(4,)``."""
        return self._y[0].copy()

    def step(self, u: np.ndarray, dt: float = DRONE_SAMPLE_TIME) -> np.ndarray:
        """Apply commands ``u`` (shape ``(4,)``, clamped to [-1, 1]) for one sample.

        Parameters
        ----------
        u : array_like, shape (4,)
            Commands ``(u_x, u_y, u_z, u_yaw)``; non-finite values are refused.
        dt : float
            Must equal the model's sample time (66 ms).

        Returns
        -------
        ndarray, shape (4,)
            The outputs one sample later.
        """
        if abs(dt - DRONE_SAMPLE_TIME) > 1e-9:
            raise ModelError(f"the drone model is discrete at T = 0.066 s, got dt = {dt!r}")
        u_arr = np.asarray(u, dtype=float)
        if u_arr.shape != (4,):
            raise ModelError(f"drone commands must have shape (4,), got {u_arr.shape}")
        if not np.all(np.isfinite(u_arr)):
            raise ModelError(f"drone commands must be finite, got {u_arr.tolist()}")
        clamped = np.clip(u_arr, self.u_min, self.u_max)
        self.saturated = clamped != u_arr
        # The sample advancing from k to k+1 uses u(k), applied now.
        u_hist = np.vstack([clamped, self._u[0]])  # u(k), u(k-1)
        y_next = -(self._a * self._y.T).sum(axis=1) + (self._b * u_hist.T).sum(axis=1)
        self._y = np.vstack([y_next, self._y[0]])
        self._u = u_hist
        self.time += DRONE_SAMPLE_TIME
        return y_next.copy()
