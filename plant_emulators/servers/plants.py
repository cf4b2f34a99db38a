"""Adapters that give each plant model the same face towards the runner.

An adapter owns a model, knows its integration step in plant time, its signal map, its
initial commands and setpoints, its default safe output and its plant-specific status
bits. It does no timing and no I/O.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from ..models.arx_file import ArxModelSpec, load_arx_model
from ..models.base import ModelError
from ..models.drone import DRONE_SAMPLE_TIME, DroneModel
from ..models.quadtank import QuadTankModel, QuadTankParams, equilibrium, load_params
from .signal_map import (
    PLANTS,
    Role,
    SignalMap,
    arx_signal_map,
    drone_signal_map,
    quadtank_signal_map,
)

__all__ = [
    "QUADTANK_STEP",
    "ArxEmulatedPlant",
    "DronePlant",
    "Plant",
    "QuadTankPlant",
    "UnsupportedOperationError",
    "make_plant",
]

QUADTANK_STEP = 0.1
"""Integration step of the quadruple tank in plant time, s."""


class UnsupportedOperationError(ValueError):
    """The plant has no such feature (e.g. flow ratios on the drone)."""


class Plant(ABC):
    """A plant model with its signal map, as the runner sees it.

    Attributes
    ----------
    name : str
        ``"quadtank"`` or ``"drone"``.
    step : float
        Integration step in plant time, s.
    signal_map : SignalMap
    """

    name: str
    step: float
    signal_map: SignalMap

    @property
    def command_names(self) -> tuple[str, ...]:
        """Names of the commands, in the model's input order."""
        return tuple(s.name for s in self.signal_map.by_role(Role.COMMAND))

    @property
    def measurement_names(self) -> tuple[str, ...]:
        """Names of the controlled outputs, in the model's output order."""
        return tuple(s.name for s in self.signal_map.by_role(Role.MEASUREMENT))

    @property
    def diagnostic_names(self) -> tuple[str, ...]:
        """Names of the published float diagnostics (e.g. tank levels)."""
        return tuple(
            s.name for s in self.signal_map.by_role(Role.DIAGNOSTIC) if s.dtype == "float32"
        )

    @abstractmethod
    def initial_commands(self) -> np.ndarray:
        """Commands at power-up, shape ``(s,)``."""

    @abstractmethod
    def initial_setpoints(self) -> np.ndarray:
        """Setpoints at power-up, shape ``(r,)``."""

    @abstractmethod
    def default_safe_output(self) -> np.ndarray:
        """Safe output applied in heartbeat fallback unless configured, shape ``(s,)``."""

    @abstractmethod
    def advance(self, u: np.ndarray) -> None:
        """Hold ``u`` (shape ``(s,)``) for one step of ``step`` seconds."""

    @abstractmethod
    def values(self) -> dict[str, float]:
        """True (noise-free) measurements and diagnostics now, by signal name."""

    @abstractmethod
    def saturated(self) -> np.ndarray:
        """Shape ``(s,)`` bool: commands clamped in the last step."""

    def overflow(self) -> np.ndarray:
        """Shape ``(n,)`` bool: tanks at their rim (empty for plants without tanks)."""
        return np.zeros(0, dtype=bool)

    @abstractmethod
    def plant_bits(self) -> int:
        """Plant-specific status bits 8-15, already shifted into place."""

    def set_flow_ratios(self, g1: float | None = None, g2: float | None = None) -> None:
        """Change the valve flow ratios (quadruple tank only)."""
        raise UnsupportedOperationError(f"the {self.name} has no flow ratios")

    def describe(self) -> dict[str, object]:
        """Plain-data parameters for status reports."""
        return {"plant": self.name, "step": self.step}


class QuadTankPlant(Plant):
    """The nonlinear quadruple tank, integrated in steps of `QUADTANK_STEP`.

    Parameters
    ----------
    params : QuadTankParams
    step : float, optional
        Integration step in plant time, s.
    h0 : array_like, shape (4,), optional
        Initial levels, cm; default the equilibrium at ``params.v_nominal``.
    """

    name = "quadtank"

    def __init__(
        self, params: QuadTankParams, *, step: float = QUADTANK_STEP, h0: object = None
    ) -> None:
        if not (isinstance(step, int | float) and math.isfinite(step) and step > 0):
            raise ModelError(f"step must be a finite number > 0 s, got {step!r}")
        self.params = params
        self.step = float(step)
        self.model = QuadTankModel(params, h0=h0)  # type: ignore[arg-type]
        self.signal_map = quadtank_signal_map(kc=params.kc, h_max=params.h_max, v_max=params.v_max)

    def initial_commands(self) -> np.ndarray:
        """Nominal pump voltages: the plant starts at rest at its operating point."""
        return np.array(self.params.v_nominal, dtype=float)

    def initial_setpoints(self) -> np.ndarray:
        """The outputs at the nominal equilibrium (clipped to the sensor range)."""
        h = np.clip(equilibrium(self.params, self.params.v_nominal), 0.0, self.params.h_max)
        return self.params.kc * h[:2]

    def default_safe_output(self) -> np.ndarray:
        """Pumps off (0 V): the tanks drain, nothing can spill over."""
        return np.zeros(2)

    def advance(self, u: np.ndarray) -> None:
        """Integrate one step with the pump voltages ``u`` (V) held."""
        self.model.step(u, self.step)

    def values(self) -> dict[str, float]:
        """``y1, y2`` (V) and ``h1..h4`` (cm)."""
        y = self.model.outputs()
        h = self.model.levels
        out = {"y1": float(y[0]), "y2": float(y[1])}
        out.update({f"h{i + 1}": float(h[i]) for i in range(4)})
        return out

    def saturated(self) -> np.ndarray:
        """Pump voltages clamped to ``[0, v_max]`` in the last step."""
        return self.model.saturated

    def overflow(self) -> np.ndarray:
        """Tanks at their rim after the last step."""
        return self.model.overflow

    def plant_bits(self) -> int:
        """Bits 8-11 overflow of h1..h4, bits 12-13 saturation of v1, v2."""
        word = 0
        for i, flag in enumerate(self.model.overflow):
            word |= int(bool(flag)) << (8 + i)
        for i, flag in enumerate(self.model.saturated):
            word |= int(bool(flag)) << (12 + i)
        return word

    def set_flow_ratios(self, g1: float | None = None, g2: float | None = None) -> None:
        """Move the three-way valves online (the paper changes g1 0.7 -> 0.6 at 30 s)."""
        self.model.set_flow_ratios(g1, g2)

    def describe(self) -> dict[str, object]:
        """Parameter set name, flow ratios and step."""
        p = self.model.params
        return {"plant": self.name, "params": p.name, "gamma": list(p.gamma), "step": self.step}


class DronePlant(Plant):
    """The linear quadrotor of eqs. (39)-(42), stepped at its 66 ms sample time."""

    name = "drone"

    def __init__(self) -> None:
        self.model = DroneModel()
        self.step = DRONE_SAMPLE_TIME
        self.signal_map = drone_signal_map()

    def initial_commands(self) -> np.ndarray:
        """All commands zero (at rest at the origin)."""
        return np.zeros(4)

    def initial_setpoints(self) -> np.ndarray:
        """The origin, heading zero."""
        return np.zeros(4)

    def default_safe_output(self) -> np.ndarray:
        """All commands zero: the drone brakes to a stop and holds."""
        return np.zeros(4)

    def advance(self, u: np.ndarray) -> None:
        """One 66 ms sample with the commands ``u`` (clamped to [-1, 1] by the model)."""
        self.model.step(u, DRONE_SAMPLE_TIME)

    def values(self) -> dict[str, float]:
        """``x, y, z`` (m) and ``yaw`` (rad)."""
        y = self.model.outputs()
        return {name: float(y[i]) for i, name in enumerate(("x", "y", "z", "yaw"))}

    def saturated(self) -> np.ndarray:
        """Commands clamped to [-1, 1] in the last sample."""
        return np.asarray(self.model.saturated, dtype=bool)

    def plant_bits(self) -> int:
        """Bits 8-11: saturation of u_x, u_y, u_z, u_yaw."""
        word = 0
        for i, flag in enumerate(self.model.saturated):
            word |= int(bool(flag)) << (8 + i)
        return word


class ArxEmulatedPlant(Plant):
    """A linear ARX plant from a model file, stepped at its sample time.

    Parameters
    ----------
    spec : ArxModelSpec
        The model (``plant_emulators.models.arx_file``); it starts at rest at its
        operating point ``(y0, u0)``. Measurement noise is the runner's (``--noise``).
    """

    name = "arx"

    def __init__(self, spec: ArxModelSpec) -> None:
        self.spec = spec
        self.model = spec.plant(noise_std=0.0)
        self.step = spec.sample_time
        self.signal_map = arx_signal_map(
            [(o.name, o.unit, o.low, o.high) for o in spec.outputs],
            [(i.name, i.unit, i.low, i.high) for i in spec.inputs],
        )
        self._lo = np.array([i.low for i in spec.inputs])
        self._hi = np.array([i.high for i in spec.inputs])
        self._saturated = np.zeros(len(spec.inputs), dtype=bool)

    def initial_commands(self) -> np.ndarray:
        """The operating point ``u0``."""
        return self.spec.u0.copy()

    def initial_setpoints(self) -> np.ndarray:
        """The operating point ``y0``."""
        return self.spec.y0.copy()

    def default_safe_output(self) -> np.ndarray:
        """The operating point ``u0`` (the model knows no safer state)."""
        return self.spec.u0.copy()

    def advance(self, u: np.ndarray) -> None:
        """One sample with the inputs ``u`` clamped to their ranges."""
        clamped = np.clip(u, self._lo, self._hi)
        self._saturated = clamped != u
        self.model.step(clamped, self.step)

    def values(self) -> dict[str, float]:
        """The outputs, by name."""
        y = self.model.outputs()
        return {o.name: float(y[i]) for i, o in enumerate(self.spec.outputs)}

    def saturated(self) -> np.ndarray:
        """Inputs clamped in the last sample."""
        return self._saturated.copy()

    def plant_bits(self) -> int:
        """Bits 8-15: saturation of the first eight inputs."""
        word = 0
        for i, flag in enumerate(self._saturated[:8]):
            word |= int(bool(flag)) << (8 + i)
        return word

    def describe(self) -> dict[str, object]:
        """Model name, orders and sample time."""
        return {
            "plant": self.name,
            "model": self.spec.name,
            "n": int(self.spec.A.shape[0]),
            "m": int(self.spec.B.shape[0]),
            "step": self.step,
        }


def make_plant(name: str, params: str | Path | QuadTankParams | None = None) -> Plant:
    """Build the adapter of a plant by name.

    Parameters
    ----------
    name : str
        ``"quadtank"`` or ``"drone"``.
    params : str, Path or QuadTankParams, optional
        Quadruple tank only: a parameter set name, a TOML file or the parameters
        (default ``"paper"``).

    Returns
    -------
    Plant

    Raises
    ------
    ValueError
        Unknown plant, or params given for the drone.
    ModelError
        Unknown or invalid parameter set.
    """
    if name == "quadtank":
        if params is None:
            params = "paper"
        p = params if isinstance(params, QuadTankParams) else load_params(params)
        return QuadTankPlant(p)
    if name == "drone":
        if params is not None:
            raise UnsupportedOperationError("the drone has no parameter sets (--params)")
        return DronePlant()
    if name == "arx":
        if params is None:
            raise UnsupportedOperationError("the arx plant needs a model file (--model FILE)")
        if isinstance(params, QuadTankParams):
            raise UnsupportedOperationError("the arx plant takes a model file")
        return ArxEmulatedPlant(load_arx_model(params))
    raise ValueError(f"unknown plant {name!r} (plants: {', '.join(PLANTS)})")
