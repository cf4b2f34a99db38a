"""Validation of a stored controller state before it is restored (private).

A state file may be damaged or hostile while still being valid JSON: every value is
checked here (types, shapes, finiteness, magnitudes, counters) and anything else is a
:class:`StateError`, never an ``OverflowError``, ``RecursionError`` or ``KeyError``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import StateError

if TYPE_CHECKING:
    from .prediction import HorizonPredictor

__all__ = [
    "MAX_COUNTER",
    "MAX_SIGNAL",
    "check_predictions",
    "check_tree",
    "counter",
    "entry",
    "finite_array",
    "flag",
    "mapping",
]

MAX_SIGNAL = 1e12
"""Largest magnitude of a stored signal (histories, inputs, offsets)."""

MAX_COUNTER = 2**53
"""Largest stored counter (samples, updates, resets)."""

_MAX_ANY = 1e16  # any stored number (the covariance is bounded by trace_max <= 1e15)
_MAX_DEPTH = 8
_MAX_TEXT = 1000


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:60]}... ({len(text)} characters)"


def check_tree(value: Any, where: str = "state") -> None:
    """Refuse anything but bounded, finite numbers, short strings, lists and mappings.

    Also for the fields a newer controller adds: they are judged generically.

    Raises
    ------
    StateError
        Naming the first bad value's place.
    """
    stack: list[tuple[Any, str, int]] = [(value, where, 0)]
    while stack:
        v, at, depth = stack.pop()
        if depth > _MAX_DEPTH:
            raise StateError(f"{at}: nested more than {_MAX_DEPTH} levels deep")
        if v is None or isinstance(v, bool):
            continue
        if isinstance(v, int | np.integer):
            if abs(int(v)) > MAX_COUNTER:
                raise StateError(f"{at}: {_shown(v)} is out of range")
        elif isinstance(v, float | np.floating):
            if not (math.isfinite(v) and abs(v) <= _MAX_ANY):
                raise StateError(f"{at}: {_shown(v)} is not a finite number of bounded size")
        elif isinstance(v, str):
            if len(v) > _MAX_TEXT:
                raise StateError(f"{at}: a string of {len(v)} characters")
        elif isinstance(v, np.ndarray):
            if v.dtype.kind not in "biuf":
                raise StateError(f"{at}: an array of {v.dtype}, not of numbers")
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                raise StateError(f"{at}: holds NaN or infinite values")
            if v.size and float(np.max(np.abs(v))) > _MAX_ANY:
                raise StateError(f"{at}: holds values beyond {_MAX_ANY:g}")
        elif isinstance(v, Mapping):
            stack.extend((x, f"{at}.{k}", depth + 1) for k, x in v.items())
        elif isinstance(v, list | tuple):
            stack.extend((x, f"{at}[{i}]", depth + 1) for i, x in enumerate(v))
        else:
            raise StateError(f"{at}: a {type(v).__name__} is not a state value")


def mapping(value: Any, where: str) -> Mapping[str, Any]:
    """``value`` as a mapping, or :class:`StateError`."""
    if not isinstance(value, Mapping):
        raise StateError(f"{where}: must be a mapping, got {type(value).__name__}")
    return value


def entry(state: Mapping[str, Any], key: str, where: str) -> Any:
    """``state[key]``, or :class:`StateError` naming the missing key."""
    if key not in state:
        raise StateError(f"{where}: has no {key!r}")
    return state[key]


def finite_array(value: Any, shape: tuple[int, ...], where: str, bound: float) -> np.ndarray:
    """A new float array of ``shape`` with finite entries of magnitude ``<= bound``.

    Raises
    ------
    StateError
        Wrong shape (ragged lists included), not numbers, NaN/inf, too large.
    """
    if isinstance(value, np.ndarray) and value.dtype.kind not in "biuf":
        raise StateError(f"{where}: an array of {value.dtype}, not of numbers")
    if isinstance(value, bool | str | bytes | Mapping):
        raise StateError(f"{where}: must be an array of shape {shape}, got {_shown(value)}")
    try:
        arr = np.array(value, dtype=float, order="F")
    except (TypeError, ValueError, OverflowError) as exc:
        raise StateError(f"{where}: not an array of numbers ({str(exc)[:80]})") from None
    if arr.shape != shape:
        raise StateError(f"{where}: has shape {arr.shape}, need {shape}")
    if not np.isfinite(arr).all():
        raise StateError(f"{where}: holds NaN or infinite values")
    if arr.size and float(np.max(np.abs(arr))) > bound:
        raise StateError(f"{where}: holds values beyond {bound:g}")
    return arr


def counter(value: Any, where: str, maximum: int = MAX_COUNTER) -> int:
    """A whole number in ``[0, maximum]`` (bools and floats refused)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise StateError(f"{where}: must be a whole number, got {_shown(value)}")
    if not 0 <= int(value) <= maximum:
        raise StateError(f"{where}: {_shown(value)} is outside [0, {maximum}]")
    return int(value)


def flag(value: Any, where: str) -> bool:
    """A bool (not a number)."""
    if not isinstance(value, bool | np.bool_):
        raise StateError(f"{where}: must be true or false, got {_shown(value)}")
    return bool(value)


def check_predictions(
    predictor: HorizonPredictor, theta: np.ndarray, expand: np.ndarray | None
) -> None:
    """Refuse a stored ``Theta`` whose predictions over the horizon overflow.

    Parameters
    ----------
    predictor : HorizonPredictor
        A scratch predictor of the controller's absolute model (it is overwritten).
    theta : ndarray, shape (d, r)
        The stored parameters.
    expand : ndarray or None
        The increments-to-absolute expansion (``offset = "delta"``), else None.
    """
    with np.errstate(all="ignore"):
        if expand is not None:
            predictor.M[:] = theta.T @ expand
            predictor.M[:, : predictor.r] += np.eye(predictor.r)
        else:
            predictor.M[:] = theta.T
        predictor.update()
        worst = max(float(np.max(np.abs(predictor.K))), float(np.max(np.abs(predictor.H))))
    if not worst <= MAX_SIGNAL:  # also NaN
        raise StateError(
            f"state.estimator.theta: the stored model's predictions over the horizon reach "
            f"{worst:.3g}: refused"
        )
