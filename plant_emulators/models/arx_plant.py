"""A linear MIMO-ARX plant, eq. (1) of the paper, for offline closed-loop simulation."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .base import ModelError

__all__ = ["ArxPlant", "demo_arx_plant"]


class ArxPlant:
    """``y(k) = sum A_i y(k-i) + sum B_i u(k-i) + c + noise``, held for one sample per step.

    Parameters
    ----------
    A : array_like, shape (n, r, r)
    B : array_like, shape (m, r, s)
    sample_time : float
        Seconds per sample.
    c : array_like, shape (r,), optional
        Constant offset of the outputs (an affine plant).
    noise_std : float
        Standard deviation of white measurement noise on ``y`` (not fed back into the
        dynamics).
    seed : int, optional
        Seed of the noise generator.
    """

    sample_time: float | None

    def __init__(
        self,
        A: ArrayLike,
        B: ArrayLike,
        sample_time: float,
        *,
        c: ArrayLike | None = None,
        noise_std: float = 0.0,
        seed: int | None = None,
    ) -> None:
        self.A = np.array(A, dtype=float)
        self.B = np.array(B, dtype=float)
        if self.A.ndim != 3 or self.A.shape[1] != self.A.shape[2]:
            raise ModelError(f"A must have shape (n, r, r), got {self.A.shape}")
        if self.B.ndim != 3 or self.B.shape[1] != self.A.shape[1]:
            raise ModelError(f"B must have shape (m, {self.A.shape[1]}, s), got {self.B.shape}")
        if not sample_time > 0:
            raise ModelError(f"sample_time must be > 0 s, got {sample_time!r}")
        self.r, self.s = self.A.shape[1], self.B.shape[2]
        self.c = np.zeros(self.r) if c is None else np.array(c, dtype=float)
        self.sample_time = float(sample_time)
        self.noise_std = float(noise_std)
        self.input_names = tuple(f"u{i + 1}" for i in range(self.s))
        self.output_names = tuple(f"y{i + 1}" for i in range(self.r))
        self._rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Return to rest at ``y = (I - sum A)^-1 c`` with zero inputs."""
        y0 = np.linalg.solve(np.eye(self.r) - self.A.sum(axis=0), self.c)
        self._y = np.tile(y0, (self.A.shape[0], 1))
        self._u = np.zeros((self.B.shape[0], self.s))
        self._meas = y0.copy()
        self.time = 0.0

    def rest(self, u: ArrayLike) -> None:
        """Put the plant at rest with the inputs ``u`` (shape ``(s,)``) held forever."""
        ua = np.asarray(u, dtype=float)
        if ua.shape != (self.s,) or not np.isfinite(ua).all():
            raise ModelError(f"u must be a finite vector of shape ({self.s},), got {ua!r}")
        y0 = np.linalg.solve(np.eye(self.r) - self.A.sum(axis=0), self.B.sum(axis=0) @ ua + self.c)
        self._y = np.tile(y0, (self.A.shape[0], 1))
        self._u = np.tile(ua, (self.B.shape[0], 1))
        self._meas = y0.copy()

    def outputs(self) -> np.ndarray:
        """Return the last measurement, shape ``(r,)``."""
        return self._meas.copy()

    def step(self, u: ArrayLike, dt: float | None = None) -> np.ndarray:
        """Apply ``u`` (shape ``(s,)``) for one sample and return the new measurement."""
        if dt is not None and abs(dt - self.sample_time) > 1e-9:
            raise ModelError(f"this plant is discrete at T = {self.sample_time} s, got dt = {dt}")
        ua = np.asarray(u, dtype=float)
        if ua.shape != (self.s,) or not np.isfinite(ua).all():
            raise ModelError(f"u must be a finite vector of shape ({self.s},), got {ua!r}")
        self._u = np.vstack([ua, self._u[:-1]])
        y = (
            np.einsum("irc,ic->r", self.A, self._y)
            + np.einsum("irc,ic->r", self.B, self._u)
            + self.c
        )
        self._y = np.vstack([y, self._y[:-1]])
        self._meas = y + self.noise_std * self._rng.standard_normal(self.r)
        self.time += self.sample_time
        return self._meas.copy()


def demo_arx_plant(noise_std: float = 0.0, seed: int | None = None) -> ArxPlant:
    """A coupled, stable 2x2 plant (n = m = 2, T = 1 s) with an operating-point offset.

    DC gain about ``[[3.2, 2.3], [1.2, 2.8]]`` (strongly coupled), poles 0.8, 0.56 (a
    complex pair) and 0.5, and
    outputs at rest at ``y = (2, 1)`` for zero inputs.
    """
    A = np.array([[[1.3, 0.1], [0.05, 1.1]], [[-0.42, -0.05], [0.0, -0.3]]])
    B = np.array([[[0.2, 0.08], [0.05, 0.25]], [[0.12, 0.06], [0.04, 0.2]]])
    c = (np.eye(2) - A.sum(axis=0)) @ np.array([2.0, 1.0])
    return ArxPlant(A, B, 1.0, c=c, noise_std=noise_std, seed=seed)
