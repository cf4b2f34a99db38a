"""The interface every plant model offers to simulators and protocol servers."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["ModelError", "PlantModel"]


class ModelError(ValueError):
    """A plant model was given an input of the wrong shape, type or value."""


@runtime_checkable
class PlantModel(Protocol):
    """A plant that can be advanced in time with held inputs.

    Attributes
    ----------
    input_names : tuple of str
        Names of the manipulated inputs, in the order of ``u``.
    output_names : tuple of str
        Names of the measured outputs, in the order of ``y``.
    sample_time : float or None
        For a discrete-time model the only step ``dt`` it accepts, in seconds; ``None`` for
        a continuous-time model that integrates any ``dt > 0``.
    time : float
        Plant time in seconds since the model was created.
    """

    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    sample_time: float | None
    time: float

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Hold ``u`` (shape ``(s,)``) for ``dt`` seconds and return the outputs ``(r,)``."""
        ...

    def outputs(self) -> np.ndarray:
        """Return the current measured outputs, shape ``(r,)``."""
        ...
