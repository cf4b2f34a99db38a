"""ARX model files: a linear plant described in TOML, for the emulator and the simulator.

::

    name = "mixer"
    sample_time_s = 1.0
    noise_std = 0.01          # white noise on every measured output, in their units
    # y(k) - y0 = sum A_i (y(k-i) - y0) + sum B_i (u(k-i) - u0)
    A = [[[1.3, 0.1], [0.05, 1.1]], [[-0.42, -0.05], [0.0, -0.3]]]     # (n, r, r)
    B = [[[0.2, 0.08, 0.1], [0.05, 0.25, -0.1]], [[0.12, 0.06, 0.05], [0.04, 0.2, 0.02]]]

    [[outputs]]
    name = "y1"
    unit = "V"
    range = [0.0, 10.0]
    y0 = 4.0                  # the operating point: y at rest for u = u0 (the offset)

    [[inputs]]
    name = "u1"
    unit = "V"
    range = [0.0, 10.0]
    u0 = 2.0

``apc-gateway identify --model-out`` writes this format; ``plant-emulator arx --model``
serves it, ``apc-gateway simulate --plant arx:FILE`` simulates it.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .arx_plant import ArxPlant
from .base import ModelError

__all__ = ["ArxModelSpec", "ArxSignal", "load_arx_model", "parse_arx_model"]

_MIN_SAMPLE_TIME_S = 1e-3
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,31}$")


@dataclass(frozen=True)
class ArxSignal:
    """One output or input of an ARX model file."""

    name: str
    unit: str
    low: float
    high: float
    rest: float
    """``y0`` of an output, ``u0`` of an input."""


@dataclass(frozen=True)
class ArxModelSpec:
    """A parsed ARX model file.

    Attributes
    ----------
    name : str
    sample_time : float
        s.
    A : ndarray, shape (n, r, r)
    B : ndarray, shape (m, r, s)
    outputs, inputs : tuple of ArxSignal
    noise_std : float
    """

    name: str
    sample_time: float
    A: np.ndarray
    B: np.ndarray
    outputs: tuple[ArxSignal, ...]
    inputs: tuple[ArxSignal, ...]
    noise_std: float = 0.0

    @property
    def y0(self) -> np.ndarray:
        """Operating point of the outputs, shape ``(r,)``."""
        return np.array([o.rest for o in self.outputs])

    @property
    def u0(self) -> np.ndarray:
        """Operating point of the inputs, shape ``(s,)``."""
        return np.array([i.rest for i in self.inputs])

    @property
    def constant(self) -> np.ndarray:
        """The constant ``c`` of ``y(k) = sum A y + sum B u + c``, shape ``(r,)``."""
        r = self.A.shape[1]
        return (np.eye(r) - self.A.sum(axis=0)) @ self.y0 - self.B.sum(axis=0) @ self.u0

    def plant(
        self,
        *,
        noise_std: float | None = None,
        seed: int | None = None,
        outputs: Sequence[str] | None = None,
        inputs: Sequence[str] | None = None,
    ) -> ArxPlant:
        """An :class:`ArxPlant` at rest at ``(y0, u0)``.

        ``outputs``/``inputs`` reorder the signals (by name) to another order, e.g. a loop
        file's.
        """
        oi = self._order([o.name for o in self.outputs], outputs, "output")
        ii = self._order([i.name for i in self.inputs], inputs, "input")
        A = self.A[:, oi][:, :, oi]
        B = self.B[:, oi][:, :, ii]
        c = self.constant[oi]
        p = ArxPlant(
            A,
            B,
            self.sample_time,
            c=c,
            noise_std=self.noise_std if noise_std is None else noise_std,
            seed=seed,
        )
        p.output_names = tuple(self.outputs[k].name for k in oi)
        p.input_names = tuple(self.inputs[k].name for k in ii)
        p.rest(self.u0[ii])
        return p

    @staticmethod
    def _order(names: list[str], wanted: Sequence[str] | None, what: str) -> list[int]:
        if wanted is None:
            return list(range(len(names)))
        if sorted(wanted) != sorted(names):
            raise ModelError(f"the model's {what}s are {', '.join(names)}, not {', '.join(wanted)}")
        return [names.index(n) for n in wanted]


def _signals(doc: dict[str, Any], key: str, rest: str, where: str) -> tuple[ArxSignal, ...]:
    items = doc.get(key)
    if not isinstance(items, list) or not items:
        raise ModelError(f"{where}: [[{key}]]: give at least one")
    out = []
    for k, item in enumerate(items):
        at = f"{where}: {key}[{k}]"
        if not isinstance(item, dict):
            raise ModelError(f"{at}: must be a table")
        unknown = set(item) - {"name", "unit", "range", rest}
        if unknown:
            raise ModelError(f"{at}: unknown key {sorted(unknown)[0]!r}")
        name = item.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise ModelError(f"{at}.name: must be a word of letters, digits and _, got {name!r}")
        rng = item.get("range", [-math.inf, math.inf])
        if (
            not isinstance(rng, list)
            or len(rng) != 2
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in rng)
            or not rng[0] < rng[1]
        ):
            raise ModelError(f"{at}.range: must be [low, high] with low < high")
        value = item.get(rest, 0.0)
        if (
            not isinstance(value, int | float)
            or isinstance(value, bool)
            or not math.isfinite(value)
        ):
            raise ModelError(f"{at}.{rest}: must be a finite number")
        if not rng[0] <= value <= rng[1]:
            raise ModelError(f"{at}.{rest}: {value:g} is outside its range")
        unit = item.get("unit", "")
        if not isinstance(unit, str) or any(ord(ch) < 32 for ch in unit):
            raise ModelError(f"{at}.unit: must be a string of one line, got {unit!r}")
        out.append(ArxSignal(name, unit, float(rng[0]), float(rng[1]), float(value)))
    names = [s.name for s in out]
    if len(set(names)) != len(names):
        raise ModelError(f"{where}: [[{key}]]: names repeat")
    return tuple(out)


def _stack(
    doc: dict[str, Any], key: str, shape: tuple[int | None, int, int], where: str
) -> np.ndarray:
    try:
        arr = np.array(doc[key], dtype=float)
    except KeyError:
        raise ModelError(f"{where}: {key}: missing") from None
    except (ValueError, TypeError):
        raise ModelError(f"{where}: {key}: must be a stack of matrices of numbers") from None
    if arr.ndim != 3 or arr.shape[1:] != shape[1:] or arr.shape[0] < 1:
        raise ModelError(f"{where}: {key}: shape {arr.shape}, need (order, {shape[1]}, {shape[2]})")
    if not np.isfinite(arr).all():
        raise ModelError(f"{where}: {key}: every coefficient must be finite")
    return arr


def parse_arx_model(doc: dict[str, Any], where: str = "model") -> ArxModelSpec:
    """Validate a decoded model file; errors name the key.

    Raises
    ------
    ModelError
    """
    unknown = set(doc) - {"name", "sample_time_s", "noise_std", "A", "B", "outputs", "inputs"}
    if unknown:
        raise ModelError(f"{where}: unknown key {sorted(unknown)[0]!r}")
    outputs = _signals(doc, "outputs", "y0", where)
    inputs = _signals(doc, "inputs", "u0", where)
    r, s = len(outputs), len(inputs)
    A = _stack(doc, "A", (None, r, r), where)
    B = _stack(doc, "B", (None, r, s), where)
    T = doc.get("sample_time_s")
    if not isinstance(T, int | float) or isinstance(T, bool) or not (math.isfinite(T) and T > 0):
        raise ModelError(f"{where}: sample_time_s: must be a number of seconds > 0")
    if T < _MIN_SAMPLE_TIME_S:
        raise ModelError(
            f"{where}: sample_time_s: {T:g} s is below {_MIN_SAMPLE_TIME_S:g} s (1 ms): the "
            "emulator could not keep up with it"
        )
    noise = doc.get("noise_std", 0.0)
    if (
        not isinstance(noise, int | float)
        or isinstance(noise, bool)
        or not (math.isfinite(noise) and noise >= 0)
    ):
        raise ModelError(f"{where}: noise_std: must be a number >= 0")
    for o in outputs:
        if noise >= o.high - o.low:
            raise ModelError(
                f"{where}: noise_std: {noise:g} is not below the width of output {o.name}'s "
                f"range [{o.low:g}, {o.high:g}]"
            )
    name = doc.get("name", "arx")
    if not isinstance(name, str) or not _NAME.match(name):
        raise ModelError(f"{where}: name: must be a word, got {name!r}")
    spec = ArxModelSpec(name, float(T), A, B, outputs, inputs, float(noise))
    try:
        np.linalg.solve(np.eye(r) - A.sum(axis=0), np.ones(r))
    except np.linalg.LinAlgError:
        raise ModelError(
            f"{where}: A: the model has no steady state (I - sum A is singular)"
        ) from None
    radius = _spectral_radius(A)
    if not radius < 1.0:
        raise ModelError(
            f"{where}: A: the model is unstable (largest pole |z| = {radius:.6g}, must be < 1): "
            "its outputs would grow without bound"
        )
    return spec


def _spectral_radius(A: np.ndarray) -> float:
    """Largest pole magnitude of ``y(k) = sum_i A_i y(k-i)`` (its companion matrix)."""
    n, r, _ = A.shape
    companion = np.zeros((n * r, n * r))
    companion[:r, :] = np.concatenate(list(A), axis=1)
    companion[r:, :-r] = np.eye((n - 1) * r)
    return float(np.max(np.abs(np.linalg.eigvals(companion))))


def load_arx_model(path: str | Path) -> ArxModelSpec:
    """Read and validate an ARX model file.

    Raises
    ------
    ModelError
        With the file and the key.
    """
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8-sig"))  # a BOM is fine
    except OSError as exc:
        raise ModelError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"{p}: not valid TOML: {exc}") from None
    return parse_arx_model(doc, str(p))
