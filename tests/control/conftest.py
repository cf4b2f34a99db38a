from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.control import ArxModel


def random_stable_arx(
    rng: np.random.Generator, r: int, s: int, n: int, m: int, radius: float = 0.8
) -> ArxModel:
    """A random ARX model whose poles lie inside |z| <= radius (rejection sampling)."""
    for _ in range(1000):
        A = rng.normal(size=(n, r, r)) * (0.6 / (n * np.sqrt(r)))
        B = rng.normal(size=(m, r, s))
        model = ArxModel(A, B)
        if np.max(np.abs(model.poles())) <= radius:
            return model
    raise RuntimeError("no stable model drawn")


def prbs(rng: np.random.Generator, samples: int, inputs: int, hold: int = 3) -> np.ndarray:
    """A pseudo-random binary sequence in {-1, 1}, each level held `hold` samples."""
    levels = rng.choice([-1.0, 1.0], size=(samples // hold + 1, inputs))
    return np.repeat(levels, hold, axis=0)[:samples]


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
