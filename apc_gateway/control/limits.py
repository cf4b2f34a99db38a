"""Actuator limits: absolute range and rate of change per input."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ._checks import broadcast_vector
from .errors import ParameterError

__all__ = ["ActuatorLimits"]


@dataclass(frozen=True, eq=False)
class ActuatorLimits:
    """Absolute limits and rate limits of ``s`` inputs.

    Parameters
    ----------
    u_min, u_max : array_like, shape (s,) or scalar
        Absolute range in engineering units; ``-inf``/``inf`` for none.
    rate_max : array_like, shape (s,) or scalar
        Largest change per second, ``> 0``; ``inf`` for none.
    size : int
        ``s``, the number of inputs.
    """

    u_min: ArrayLike
    u_max: ArrayLike
    rate_max: ArrayLike = np.inf
    size: int = 1
    _has_rate: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        lo = broadcast_vector(self.u_min, self.size, "u_min")
        hi = broadcast_vector(self.u_max, self.size, "u_max")
        rate = broadcast_vector(self.rate_max, self.size, "rate_max")
        if (lo > hi).any():
            i = int(np.flatnonzero(lo > hi)[0])
            raise ParameterError(f"u_min[{i}] = {lo[i]} is above u_max[{i}] = {hi[i]}")
        if (rate <= 0).any():
            i = int(np.flatnonzero(rate <= 0)[0])
            raise ParameterError(f"rate_max[{i}] must be > 0, got {rate[i]}")
        for name, arr in (("u_min", lo), ("u_max", hi), ("rate_max", rate)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "_has_rate", bool(np.isfinite(rate).any()))

    @classmethod
    def unlimited(cls, size: int) -> ActuatorLimits:
        """No limits on ``size`` inputs."""
        return cls(-np.inf, np.inf, np.inf, size)

    def apply(self, u: np.ndarray, u_prev: np.ndarray, sample_time: float) -> np.ndarray:
        """Limit ``u`` given the previous applied input.

        The rate limit is applied first, the absolute range last, so the result is
        always inside ``[u_min, u_max]`` even when ``u_prev`` was not.

        Parameters
        ----------
        u : ndarray, shape (s,)
            Requested input.
        u_prev : ndarray, shape (s,)
            Input applied at the previous sample.
        sample_time : float
            Period in seconds.

        Returns
        -------
        ndarray, shape (s,)
            The limited input (a new array); compare with ``u`` to see what was changed.
        """
        if self._has_rate:
            step = self.rate_max * sample_time
            out = np.minimum(np.maximum(u, u_prev - step), u_prev + step)
        else:
            out = u
        return np.minimum(np.maximum(out, self.u_min), self.u_max)

    def clip(self, u: np.ndarray) -> np.ndarray:
        """Clip ``u`` to the absolute range only, shape ``(s,)``."""
        return np.minimum(np.maximum(u, self.u_min), self.u_max)
