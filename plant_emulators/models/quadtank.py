"""Nonlinear quadruple-tank process (Johansson 2000) and its linearisation, eqs. (48)-(57).

Four tanks, two pumps. Pump 1 (voltage ``v1``) feeds tank 1 (share ``g1``) and tank 4
(share ``1 - g1``); pump 2 feeds tank 2 (``g2``) and tank 3 (``1 - g2``). The upper tanks
3 and 4 drain into the lower tanks 1 and 2. With Torricelli's law for the outlets::

    dh1/dt = (-a1 sqrt(2 g h1) + a3 sqrt(2 g h3) + g1 k1 v1) / A1
    dh2/dt = (-a2 sqrt(2 g h2) + a4 sqrt(2 g h4) + g2 k2 v2) / A2
    dh3/dt = (-a3 sqrt(2 g h3) + (1 - g2) k2 v2) / A3
    dh4/dt = (-a4 sqrt(2 g h4) + (1 - g1) k1 v1) / A4
    y = kc (h1, h2)

Units throughout: levels ``h`` in cm, areas in cm^2, pump gains ``k`` in cm^3/(V s),
voltages in V, time in s, sensor gain ``kc`` in V/cm (so ``y`` is in V).

The linearised system is minimum phase exactly when ``g1 + g2 > 1`` (Table 2 of the
paper); one transmission zero is at the origin for ``g1 + g2 = 1`` and in the right
half plane for ``g1 + g2 < 1``.

Errata of the paper handled here:

- Table 3 gives the unit of ``k_i`` as V/cm; it is a pump gain in cm^3/(V s).
- Eq. (57) writes both off-diagonal gains with the constant of their row
  (``c1 = T1 k1 kc / A1`` in ``G12``, ``c2 = T2 k2 kc / A2`` in ``G21``). Deriving
  ``C (sI - A)^-1 B`` from eqs. (48)-(51) gives ``k2`` in ``G12`` and ``k1`` in ``G21``,
  i.e. ``G12 = (1 - g2) c1 (k2/k1) / ((1 + s T1)(1 + s T3))`` and
  ``G21 = (1 - g1) c2 (k1/k2) / ((1 + s T2)(1 + s T4))``. Both forms agree when
  ``k1 = k2`` (the paper's Table 3) and ``det G(s)``, hence the zeros, is the same.
"""

from __future__ import annotations

import math
import numbers
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .base import ModelError

__all__ = [
    "QUADTANK_PARAMETER_SETS",
    "QuadTankModel",
    "QuadTankParams",
    "derivatives",
    "equilibrium",
    "is_minimum_phase",
    "linearize",
    "load_params",
    "time_constants",
    "transfer_function_matrix",
    "transmission_zeros",
]


def _is_real(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def _check_scalar(
    name: str,
    x: object,
    unit: str = "",
    *,
    lo: float = 0.0,
    lo_open: bool = True,
    hi: float | None = None,
) -> float:
    """Validate one finite number in ``(lo, hi]`` (or ``[lo, hi]``); return it as float."""
    if not _is_real(x) or not math.isfinite(float(x)):  # type: ignore[arg-type]
        raise ModelError(f"{name} must be a finite number, got {x!r}")
    xf = float(x)  # type: ignore[arg-type]
    bad_lo = xf <= lo if lo_open else xf < lo
    if bad_lo or (hi is not None and xf > hi):
        if hi is None:
            where = f"{'>' if lo_open else '>='} {lo:g}"
        else:
            where = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ModelError(f"{name} must be {where}{unit}, got {xf!r}")
    return xf


def _check_vector(
    name: str,
    value: object,
    n: int,
    unit: str = "",
    *,
    lo: float = 0.0,
    lo_open: bool = True,
    hi: float | None = None,
) -> tuple[float, ...]:
    """Validate a length-``n`` sequence of numbers in an interval; return a float tuple."""
    if isinstance(value, str | bytes | Mapping) or not hasattr(value, "__len__"):
        raise ModelError(f"{name} must be a sequence of {n} numbers, got {value!r}")
    items = list(value)  # type: ignore[call-overload]
    if len(items) != n:
        raise ModelError(f"{name} must have {n} values, got {len(items)}")
    return tuple(
        _check_scalar(f"{name}[{i}]", x, unit, lo=lo, lo_open=lo_open, hi=hi)
        for i, x in enumerate(items)
    )


@dataclass(frozen=True)
class QuadTankParams:
    """Physical constants and operating point of one quadruple-tank rig.

    Every field is validated on construction (`ModelError` names the offending field);
    sequences are stored as tuples of float.

    Attributes
    ----------
    name : str
        Label of the parameter set.
    A : tuple of 4 float
        Tank cross sections ``A1..A4``, cm^2, > 0.
    a : tuple of 4 float
        Outlet hole cross sections ``a1..a4``, cm^2, ``0 < a_i < A_i``.
    k : tuple of 2 float
        Pump gains ``k1, k2``, cm^3/(V s), > 0.
    gamma : tuple of 2 float
        Flow ratios ``g1, g2`` of the three-way valves, in [0, 1].
    kc : float
        Level sensor gain, V/cm, > 0.
    g : float
        Gravitational acceleration, cm/s^2.
    h_max : float
        Height of every tank, cm; a level is clipped there (the tank spills over).
    v_nominal : tuple of 2 float
        Nominal pump voltages ``v1, v2`` (the operating point), V, in [0, v_max].
    v_max : float
        Pump voltage range is ``[0, v_max]``, V.
    """

    name: str
    A: tuple[float, float, float, float]
    a: tuple[float, float, float, float]
    k: tuple[float, float]
    gamma: tuple[float, float]
    kc: float
    g: float = 981.0
    h_max: float = 20.0
    v_nominal: tuple[float, float] = (3.0, 3.0)
    v_max: float = 10.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ModelError(f"name must be a non-empty string, got {self.name!r}")
        A = _check_vector("A", self.A, 4, " cm^2")
        a = _check_vector("a", self.a, 4, " cm^2")
        for i in range(4):
            if a[i] >= A[i]:
                raise ModelError(
                    f"a[{i}] must be smaller than A[{i}] = {A[i]!r} cm^2, got {a[i]!r}"
                )
        k = _check_vector("k", self.k, 2, " cm^3/(V s)")
        gamma = _check_vector("gamma", self.gamma, 2, lo_open=False, hi=1.0)
        kc = _check_scalar("kc", self.kc, " V/cm")
        g = _check_scalar("g", self.g, " cm/s^2")
        h_max = _check_scalar("h_max", self.h_max, " cm")
        v_max = _check_scalar("v_max", self.v_max, " V")
        v_nom = _check_vector("v_nominal", self.v_nominal, 2, " V", lo_open=False, hi=v_max)
        for fname, val in (
            ("A", A),
            ("a", a),
            ("k", k),
            ("gamma", gamma),
            ("kc", kc),
            ("g", g),
            ("h_max", h_max),
            ("v_nominal", v_nom),
            ("v_max", v_max),
        ):
            object.__setattr__(self, fname, val)

    def with_gamma(self, g1: float | None = None, g2: float | None = None) -> QuadTankParams:
        """Return a copy with new flow ratios; ``None`` keeps the current value.

        Parameters
        ----------
        g1, g2 : float, optional
            New flow ratios in [0, 1].

        Returns
        -------
        QuadTankParams
            The validated copy (the name is kept).
        """
        new = (
            self.gamma[0] if g1 is None else g1,
            self.gamma[1] if g2 is None else g2,
        )
        return replace(self, gamma=new)  # type: ignore[arg-type]


_JOHANSSON_A = (28.0, 32.0, 28.0, 32.0)
_JOHANSSON_a = (0.071, 0.057, 0.071, 0.057)

QUADTANK_PARAMETER_SETS: Mapping[str, QuadTankParams] = MappingProxyType(
    {
        # The paper's Table 3. Flow ratios g1 = 0.7, g2 = 0.6 (the start of the paper's run,
        # which moves g1 to 0.6 at 30 s). The paper gives no operating point: v = 2.5 V on
        # both pumps puts the lower tanks mid-range, h = (10.96, 7.34, 1.45, 0.82) cm, i.e.
        # y = (5.48, 3.67) V, with room for set-point steps up to the 20 cm rim (h1 spills
        # above about 3.4 V on both pumps). Johansson's 3.0 V would give h1 = 15.8 cm.
        "paper": QuadTankParams(
            name="paper",
            A=(4.9, 4.9, 4.9, 4.9),
            a=(0.03, 0.03, 0.03, 0.03),
            k=(1.6, 1.6),
            gamma=(0.7, 0.6),
            kc=0.5,
            g=981.0,
            v_nominal=(2.5, 2.5),
        ),
        # Johansson (2000), Tables I-II, minimum-phase operating point P-.
        "johansson-minus": QuadTankParams(
            name="johansson-minus",
            A=_JOHANSSON_A,
            a=_JOHANSSON_a,
            k=(3.33, 3.35),
            gamma=(0.70, 0.60),
            kc=0.5,
            g=981.0,
            v_nominal=(3.0, 3.0),
        ),
        # Johansson (2000), non-minimum-phase operating point P+.
        "johansson-plus": QuadTankParams(
            name="johansson-plus",
            A=_JOHANSSON_A,
            a=_JOHANSSON_a,
            k=(3.14, 3.29),
            gamma=(0.43, 0.34),
            kc=0.5,
            g=981.0,
            v_nominal=(3.15, 3.15),
        ),
    }
)
"""Named parameter sets: ``"paper"`` (Table 3), ``"johansson-minus"`` (P-),
``"johansson-plus"`` (P+)."""

_FIELD_NAMES = tuple(f.name for f in fields(QuadTankParams))
_REQUIRED = ("A", "a", "k", "gamma", "kc")


def load_params(spec: str | Path) -> QuadTankParams:
    """Return a named parameter set or read one from a TOML file.

    Parameters
    ----------
    spec : str or Path
        A key of `QUADTANK_PARAMETER_SETS`, or the path of a TOML file whose top-level
        keys are the fields of `QuadTankParams`. ``A``, ``a``, ``k``, ``gamma`` and ``kc``
        are required; ``g``, ``h_max``, ``v_nominal`` and ``v_max`` take the dataclass
        defaults; ``name`` defaults to the file's stem. Unknown keys are refused.

    Returns
    -------
    QuadTankParams

    Raises
    ------
    ModelError
        Unknown name, unreadable or invalid TOML, a missing or unknown key, or a value out
        of range; the message starts with the file path and names the key.
    """
    if isinstance(spec, str) and spec in QUADTANK_PARAMETER_SETS:
        return QUADTANK_PARAMETER_SETS[spec]
    path = Path(spec)
    if not path.is_file():
        names = ", ".join(repr(n) for n in QUADTANK_PARAMETER_SETS)
        raise ModelError(
            f"unknown quadruple-tank parameter set {str(spec)!r}: "
            f"expected one of {names} or the path of a TOML file"
        )
    try:
        with path.open("rb") as fh:
            data: dict[str, Any] = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{path}: invalid TOML: {exc}") from exc
    except OSError as exc:
        raise ModelError(f"{path}: cannot read: {exc}") from exc
    unknown = sorted(set(data) - set(_FIELD_NAMES))
    if unknown:
        raise ModelError(f"{path}: unknown key {unknown[0]!r} (allowed: {', '.join(_FIELD_NAMES)})")
    for key in _REQUIRED:
        if key not in data:
            raise ModelError(f"{path}: missing key {key!r}")
    data.setdefault("name", path.stem)
    try:
        return QuadTankParams(**data)
    except ModelError as exc:
        raise ModelError(f"{path}: {exc}") from exc


def _as_voltages(params: QuadTankParams, v: ArrayLike | None) -> np.ndarray:
    if v is None:
        return np.array(params.v_nominal, dtype=float)
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"pump voltages must be numbers, got {v!r}") from exc
    if arr.shape != (2,):
        raise ModelError(f"pump voltages must have shape (2,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"pump voltages must be finite, got {arr.tolist()}")
    return arr


def _as_levels(h: ArrayLike, *, what: str = "levels") -> np.ndarray:
    try:
        arr = np.asarray(h, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{what} must be numbers, got {h!r}") from exc
    if arr.shape != (4,):
        raise ModelError(f"{what} must have shape (4,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{what} must be finite, got {arr.tolist()}")
    return arr


def equilibrium(params: QuadTankParams, v: ArrayLike) -> np.ndarray:
    """Steady-state levels for constant pump voltages, in closed form.

    The upper tanks balance their own inflow, ``a3 sqrt(2 g h3) = (1 - g2) k2 v2`` and
    ``a4 sqrt(2 g h4) = (1 - g1) k1 v1``; the lower tanks then balance the direct flow plus
    the upper tank's outflow, ``a1 sqrt(2 g h1) = g1 k1 v1 + (1 - g2) k2 v2`` and
    ``a2 sqrt(2 g h2) = g2 k2 v2 + (1 - g1) k1 v1``. Levels are not limited to ``h_max``
    (a result above it means the tank would spill over).

    Parameters
    ----------
    params : QuadTankParams
    v : array_like, shape (2,)
        Pump voltages ``v1, v2`` in V, ``>= 0`` (not clamped to ``v_max``).

    Returns
    -------
    ndarray, shape (4,)
        ``h1..h4`` in cm.
    """
    v_arr = _as_voltages(params, v)
    if np.any(v_arr < 0.0):
        raise ModelError(f"pump voltages must be >= 0 V, got {v_arr.tolist()}")
    g1, g2 = params.gamma
    k1, k2 = params.k
    q3 = (1.0 - g2) * k2 * v_arr[1]  # cm^3/s into tank 3
    q4 = (1.0 - g1) * k1 * v_arr[0]
    q1 = g1 * k1 * v_arr[0] + q3  # through outlet 1 at steady state
    q2 = g2 * k2 * v_arr[1] + q4
    q = np.array([q1, q2, q3, q4])
    return (q / np.asarray(params.a)) ** 2 / (2.0 * params.g)


def derivatives(params: QuadTankParams, h: ArrayLike, v: ArrayLike) -> np.ndarray:
    """Right-hand side of the nonlinear model, ``dh/dt`` in cm/s.

    Negative levels are treated as empty (``sqrt(max(h, 0))``); voltages are used as given
    (no clamping), so this is also the function to differentiate numerically.

    Parameters
    ----------
    params : QuadTankParams
    h : array_like, shape (4,)
        Levels in cm.
    v : array_like, shape (2,)
        Pump voltages in V.

    Returns
    -------
    ndarray, shape (4,)
    """
    h_arr = _as_levels(h)
    v_arr = _as_voltages(params, v)
    A = np.asarray(params.A)
    out = np.asarray(params.a) * np.sqrt(2.0 * params.g * np.maximum(h_arr, 0.0))
    g1, g2 = params.gamma
    k1, k2 = params.k
    inflow = np.array(
        [
            out[2] + g1 * k1 * v_arr[0],
            out[3] + g2 * k2 * v_arr[1],
            (1.0 - g2) * k2 * v_arr[1],
            (1.0 - g1) * k1 * v_arr[0],
        ]
    )
    return (inflow - out) / A


def _operating_levels(
    params: QuadTankParams, h0: ArrayLike | None, v0: ArrayLike | None = None
) -> np.ndarray:
    """Resolve and check the linearisation point: every level must be > 0 cm."""
    if h0 is None:
        h = equilibrium(params, _as_voltages(params, v0))
    else:
        h = _as_levels(h0, what="h0")
        if v0 is not None:
            h_eq = equilibrium(params, v0)
            if not np.allclose(h, h_eq, rtol=1e-6, atol=1e-6):
                raise ModelError(
                    f"h0 = {h.tolist()} cm is not the equilibrium for v0 = "
                    f"{np.asarray(v0, dtype=float).tolist()} V ({h_eq.tolist()} cm)"
                )
    if np.any(h <= 0.0):
        raise ModelError(f"the linearisation needs every level > 0 cm, got h0 = {h.tolist()}")
    return h


def time_constants(params: QuadTankParams, h0: ArrayLike | None) -> np.ndarray:
    """Tank time constants of eq. (56), ``T_i = A_i / a_i sqrt(2 h_i^0 / g)``.

    Parameters
    ----------
    params : QuadTankParams
    h0 : array_like, shape (4,), or None
        Operating levels in cm, all > 0; ``None`` means the equilibrium at
        ``params.v_nominal``.

    Returns
    -------
    ndarray, shape (4,)
        ``T1..T4`` in s.
    """
    h = _operating_levels(params, h0)
    return np.asarray(params.A) / np.asarray(params.a) * np.sqrt(2.0 * h / params.g)


def linearize(
    params: QuadTankParams, h0: ArrayLike | None, v0: ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """State-space matrices of eqs. (48)-(51) at an operating point.

    The states are the deviations ``h - h0`` (cm), the inputs ``v - v0`` (V), the outputs
    ``y - kc h0[:2]`` (V); ``D = 0`` (eq. 52).

    Parameters
    ----------
    params : QuadTankParams
    h0 : array_like, shape (4,), or None
        Operating levels in cm, all > 0. ``None`` means ``equilibrium(params, v0)``.
    v0 : array_like, shape (2,), optional
        Operating voltages in V (default ``params.v_nominal`` when ``h0`` is None). The
        matrices do not depend on ``v0``; when both ``h0`` and ``v0`` are given, ``h0``
        must be the equilibrium for ``v0`` (rel./abs. 1e-6) or `ModelError` is raised,
        because a Jacobian away from a steady state misses the drift term.

    Returns
    -------
    A : ndarray, shape (4, 4)
        In 1/s, eq. (49).
    B : ndarray, shape (4, 2)
        In cm/(V s), eq. (50).
    C : ndarray, shape (2, 4)
        In V/cm, eq. (51).
    """
    h = _operating_levels(params, h0, v0)
    T = np.asarray(params.A) / np.asarray(params.a) * np.sqrt(2.0 * h / params.g)
    A1, A2, A3, A4 = params.A
    g1, g2 = params.gamma
    k1, k2 = params.k
    A = np.diag(-1.0 / T)
    A[0, 2] = A3 / (A1 * T[2])
    A[1, 3] = A4 / (A2 * T[3])
    B = np.array(
        [
            [g1 * k1 / A1, 0.0],
            [0.0, g2 * k2 / A2],
            [0.0, (1.0 - g2) * k2 / A3],
            [(1.0 - g1) * k1 / A4, 0.0],
        ]
    )
    C = np.zeros((2, 4))
    C[0, 0] = C[1, 1] = params.kc
    return A, B, C


def transfer_function_matrix(
    params: QuadTankParams, h0: ArrayLike | None, s: complex
) -> np.ndarray:
    """Evaluate the 2x2 transfer-function matrix ``G(s)`` of eq. (57), corrected.

    ``G11 = g1 c1 / (1 + s T1)``, ``G12 = (1 - g2) c1 (k2/k1) / ((1 + s T1)(1 + s T3))``,
    ``G21 = (1 - g1) c2 (k1/k2) / ((1 + s T2)(1 + s T4))``, ``G22 = g2 c2 / (1 + s T2)``
    with ``c1 = T1 k1 kc / A1``, ``c2 = T2 k2 kc / A2``. The ``k2/k1`` and ``k1/k2``
    factors correct the paper's eq. (57) (see the module docstring); the result equals
    ``C (sI - A)^-1 B`` of `linearize`.

    Parameters
    ----------
    params : QuadTankParams
    h0 : array_like, shape (4,), or None
        Operating levels in cm (``None``: equilibrium at ``v_nominal``).
    s : complex
        Laplace variable in 1/s; must not be a pole ``-1/T_i``.

    Returns
    -------
    ndarray, shape (2, 2), complex
        From ``(v1, v2)`` in V to ``(y1, y2)`` in V.
    """
    T1, T2, T3, T4 = time_constants(params, h0)
    s = complex(s)
    A1, A2, _, _ = params.A
    g1, g2 = params.gamma
    k1, k2 = params.k
    kc = params.kc
    d1, d2, d3, d4 = (1.0 + s * T1), (1.0 + s * T2), (1.0 + s * T3), (1.0 + s * T4)
    if min(abs(d1), abs(d2), abs(d3), abs(d4)) < 1e-12:
        raise ModelError(f"s = {s} is a pole of G(s)")
    c1 = T1 * k1 * kc / A1
    c2 = T2 * k2 * kc / A2
    return np.array(
        [
            [g1 * c1 / d1, (1.0 - g2) * c1 * (k2 / k1) / (d1 * d3)],
            [(1.0 - g1) * c2 * (k1 / k2) / (d2 * d4), g2 * c2 / d2],
        ],
        dtype=complex,
    )


def transmission_zeros(params: QuadTankParams, h0: ArrayLike | None) -> np.ndarray:
    """Zeros of ``det G(s)`` by Johansson's formula.

    ``det G(s)`` has the numerator ``g1 g2 (1 + s T3)(1 + s T4) - (1 - g1)(1 - g2)``, so
    the zeros are the roots of ``T3 T4 s^2 + (T3 + T4) s + 1 - eta`` with
    ``eta = (1 - g1)(1 - g2) / (g1 g2)``. They are always real; both are negative for
    ``g1 + g2 > 1``, one is at the origin for ``g1 + g2 = 1`` and one is positive for
    ``g1 + g2 < 1``. For ``g1 = 1`` or ``g2 = 1`` they are ``-1/T3, -1/T4`` and cancel
    against poles of ``G``.

    Parameters
    ----------
    params : QuadTankParams
    h0 : array_like, shape (4,), or None
        Operating levels in cm (``None``: equilibrium at ``v_nominal``).

    Returns
    -------
    ndarray, shape (2,), float
        The zeros in 1/s, ascending.

    Raises
    ------
    ModelError
        If ``g1 g2 = 0``: ``det G`` has no finite zeros then.
    """
    _, _, T3, T4 = time_constants(params, h0)
    g1, g2 = params.gamma
    if g1 * g2 == 0.0:
        raise ModelError(f"det G(s) has no finite zeros for g1 * g2 = 0 (gamma = {params.gamma})")
    eta = (1.0 - g1) * (1.0 - g2) / (g1 * g2)
    a, b, c = T3 * T4, T3 + T4, 1.0 - eta
    disc = (T3 - T4) ** 2 + 4.0 * T3 * T4 * eta  # = b^2 - 4ac >= 0
    root = math.sqrt(disc)
    # Numerically stable pair: q = -(b + sqrt(disc))/2, zeros q/a and c/q.
    q = -0.5 * (b + root)
    return np.sort(np.array([q / a, c / q]))


def is_minimum_phase(params: QuadTankParams) -> bool:
    """Return True when the linearised plant is minimum phase, ``g1 + g2 > 1``.

    The boundary ``g1 + g2 = 1`` (a zero at the origin) counts as not minimum phase.
    """
    return params.gamma[0] + params.gamma[1] > 1.0


class QuadTankModel:
    """Nonlinear quadruple tank driven by two pump voltages, measured by two level sensors.

    Integration is classical fixed-step RK4: each call of `step` splits ``dt`` into
    ``ceil(dt / max_substep)`` equal sub-steps. Inside a sub-step a negative stage level is
    treated as empty; after each sub-step the levels are clipped to ``[0, h_max]`` (a tank
    at the rim spills over and its `overflow` flag is set). Equilibria are fixed points of
    the scheme, so the simulated steady state equals `equilibrium` to rounding.

    Parameters
    ----------
    params : QuadTankParams
        Physical constants; the flow ratios can be changed later with `set_flow_ratios`.
    h0 : array_like, shape (4,), optional
        Initial levels in cm, in ``[0, h_max]``. Default: the equilibrium at
        ``params.v_nominal`` (clipped to ``[0, h_max]``).
    noise_std : float, optional
        Standard deviation of the gaussian sensor noise added to ``y`` by `step`, in V.
    seed : int, optional
        Seed of the noise generator (``numpy.random.default_rng``); `reset` re-seeds it,
        so a reset model repeats the same noise sequence.
    max_substep : float, optional
        Longest RK4 sub-step in s (default 0.1 s; the shortest time constant of the
        built-in sets at their operating points is 6.7 s).

    Attributes
    ----------
    time : float
        Plant time in s since creation or the last `reset`.

    Notes
    -----
    `outputs` returns the last measurement produced by `step` (noise included), so a
    protocol server polling it between steps sees the same value the simulation saw;
    before the first step (and after `reset`) it is the noise-free ``kc * h0[:2]``.
    Measurements are not clipped to the sensor range.
    """

    input_names = ("v1", "v2")
    output_names = ("y1", "y2")
    sample_time: float | None = None

    def __init__(
        self,
        params: QuadTankParams,
        *,
        h0: ArrayLike | None = None,
        noise_std: float = 0.0,
        seed: int | None = None,
        max_substep: float = 0.1,
    ) -> None:
        if not isinstance(params, QuadTankParams):
            raise ModelError(f"params must be a QuadTankParams, got {type(params).__name__}")
        if h0 is None:
            h_init = np.clip(equilibrium(params, params.v_nominal), 0.0, params.h_max)
        else:
            h_init = _as_levels(h0, what="h0")
            if np.any(h_init < 0.0) or np.any(h_init > params.h_max):
                raise ModelError(f"h0 must be in [0, {params.h_max:g}] cm, got {h_init.tolist()}")
        self._noise_std = _check_scalar("noise_std", noise_std, " V", lo_open=False)
        self._max_substep = _check_scalar("max_substep", max_substep, " s")
        self._initial_params = params
        self._h0 = h_init.copy()
        self._seed = seed
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Return to ``h0``, time zero, the initial flow ratios and a re-seeded noise rng."""
        self._params = self._initial_params
        self._set_constants()
        self._h = [float(x) for x in self._h0]
        self.time = 0.0
        self._rng = np.random.default_rng(self._seed)
        self._y = self._params.kc * np.array(self._h[:2])
        self._saturated = np.zeros(2, dtype=bool)
        self._overflow = np.array([x >= self._params.h_max for x in self._h])

    def _set_constants(self) -> None:
        p = self._params
        root2g = math.sqrt(2.0 * p.g)
        # Outflow coefficient of tank i over the area it drains from / into.
        self._c = tuple(p.a[i] * root2g / p.A[i] for i in range(4))
        self._c31 = p.a[2] * root2g / p.A[0]  # tank 3 -> tank 1
        self._c42 = p.a[3] * root2g / p.A[1]  # tank 4 -> tank 2
        g1, g2 = p.gamma
        k1, k2 = p.k
        # Inflow per volt: (pump 1 -> tank 1, pump 2 -> tank 2, pump 2 -> 3, pump 1 -> 4).
        self._b = (
            g1 * k1 / p.A[0],
            g2 * k2 / p.A[1],
            (1.0 - g2) * k2 / p.A[2],
            (1.0 - g1) * k1 / p.A[3],
        )

    @property
    def params(self) -> QuadTankParams:
        """Current parameters, including flow ratios changed by `set_flow_ratios`."""
        return self._params

    @property
    def levels(self) -> np.ndarray:
        """Tank levels ``h1..h4`` now, shape ``(4,)``, cm (a copy)."""
        return np.array(self._h)

    @property
    def overflow(self) -> np.ndarray:
        """Shape ``(4,)`` bool: the level reached ``h_max`` during the last `step`."""
        return self._overflow.copy()

    @property
    def saturated(self) -> np.ndarray:
        """Shape ``(2,)`` bool: the last command was clamped to ``[0, v_max]``."""
        return self._saturated.copy()

    def set_flow_ratios(self, g1: float | None = None, g2: float | None = None) -> None:
        """Move the three-way valves online; ``None`` keeps a ratio unchanged.

        Levels are continuous across the change; the new ratios act from the next `step`.

        Parameters
        ----------
        g1, g2 : float, optional
            New flow ratios in [0, 1].
        """
        self._params = self._params.with_gamma(g1, g2)
        self._set_constants()

    # --------------------------------------------------------------- dynamics
    def outputs(self) -> np.ndarray:
        """Return the last measurement ``y`` (shape ``(2,)``, V); see the class notes."""
        return self._y.copy()

    def step(self, u: ArrayLike, dt: float) -> np.ndarray:
        """Hold the pump voltages ``u`` for ``dt`` seconds and measure.

        Parameters
        ----------
        u : array_like, shape (2,)
            Pump voltages ``v1, v2`` in V; finite, clamped to ``[0, v_max]`` (see
            `saturated`).
        dt : float
            Duration in s, finite and > 0.

        Returns
        -------
        ndarray, shape (2,)
            ``y = kc (h1, h2)`` in V at the end of the step, plus sensor noise.

        Raises
        ------
        ModelError
            Non-finite or wrongly shaped ``u``, or ``dt`` not a finite number > 0. The
            state is unchanged then.
        """
        if not _is_real(dt) or not math.isfinite(float(dt)) or float(dt) <= 0.0:
            raise ModelError(f"dt must be a finite number > 0 s, got {dt!r}")
        dt = float(dt)
        try:
            u_arr = np.asarray(u, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"pump voltages must be numbers, got {u!r}") from exc
        if u_arr.shape != (2,):
            raise ModelError(f"pump voltages must have shape (2,), got {u_arr.shape}")
        if not np.all(np.isfinite(u_arr)):
            raise ModelError(f"pump voltages must be finite, got {u_arr.tolist()}")
        v_max = self._params.v_max
        clamped = np.clip(u_arr, 0.0, v_max)
        self._saturated = clamped != u_arr
        v1, v2 = float(clamped[0]), float(clamped[1])

        n = max(1, math.ceil(dt / self._max_substep * (1.0 - 1e-12)))
        self._h, over = self._integrate(self._h, v1, v2, dt / n, n)
        self._overflow = np.array(over)
        self.time += dt

        y = self._params.kc * np.array(self._h[:2])
        if self._noise_std > 0.0:
            y = y + self._rng.normal(0.0, self._noise_std, size=2)
        self._y = y
        return y.copy()

    def _integrate(
        self, h: list[float], v1: float, v2: float, hstep: float, n: int
    ) -> tuple[list[float], list[bool]]:
        """Advance ``n`` RK4 sub-steps of length ``hstep`` with voltages held (scalar code).

        Plain floats and `math.sqrt` beat numpy on four states by an order of magnitude.
        """
        c1, c2, c3, c4 = self._c
        c31, c42 = self._c31, self._c42
        b1, b2, b3, b4 = self._b
        # Constant inflows over the step, cm/s.
        f1, f2, f3, f4 = b1 * v1, b2 * v2, b3 * v2, b4 * v1
        h_max = self._params.h_max
        sqrt = math.sqrt
        h1, h2, h3, h4 = h
        over = [False, False, False, False]
        half = 0.5 * hstep
        sixth = hstep / 6.0

        def rhs(x1: float, x2: float, x3: float, x4: float) -> tuple[float, float, float, float]:
            r3 = sqrt(x3) if x3 > 0.0 else 0.0
            r4 = sqrt(x4) if x4 > 0.0 else 0.0
            r1 = sqrt(x1) if x1 > 0.0 else 0.0
            r2 = sqrt(x2) if x2 > 0.0 else 0.0
            return (
                f1 - c1 * r1 + c31 * r3,
                f2 - c2 * r2 + c42 * r4,
                f3 - c3 * r3,
                f4 - c4 * r4,
            )

        for _ in range(n):
            k1 = rhs(h1, h2, h3, h4)
            k2 = rhs(h1 + half * k1[0], h2 + half * k1[1], h3 + half * k1[2], h4 + half * k1[3])
            k3 = rhs(h1 + half * k2[0], h2 + half * k2[1], h3 + half * k2[2], h4 + half * k2[3])
            k4 = rhs(h1 + hstep * k3[0], h2 + hstep * k3[1], h3 + hstep * k3[2], h4 + hstep * k3[3])
            new = [
                h1 + sixth * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
                h2 + sixth * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
                h3 + sixth * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
                h4 + sixth * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
            ]
            for i in range(4):
                if new[i] < 0.0:
                    new[i] = 0.0
                elif new[i] >= h_max:
                    new[i] = h_max
                    over[i] = True
            h1, h2, h3, h4 = new
        return [h1, h2, h3, h4], over
