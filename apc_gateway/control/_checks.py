"""Small validation helpers shared by the control modules (private)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas

from .errors import DimensionError, MeasurementError, ParameterError

__all__ = ["as_finite_vector", "as_matrix_stack", "broadcast_vector", "positive_int"]

_ddot = blas.ddot


def as_finite_vector(value: ArrayLike, size: int, name: str) -> np.ndarray:
    """Return ``value`` as a new float vector of shape ``(size,)``; refuse NaN/inf.

    Raises
    ------
    DimensionError
        If the shape is not ``(size,)``.
    MeasurementError
        If an element is NaN or infinite (the message names the first bad index).
    """
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,) and size:
        arr = value.copy()
        # one BLAS dot is finite only if every element is (NaN/inf always propagate); a
        # huge finite vector can overflow it, and then gets the element-wise check below
        if math.isfinite(_ddot(arr, arr)):
            return arr
    else:
        arr = np.array(value, dtype=float, copy=True)
    if arr.ndim == 0 and size == 1:
        arr = arr.reshape(1)
    if arr.shape != (size,):
        raise DimensionError(f"{name} must have shape ({size},), got {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise MeasurementError(f"{name}[{bad}] is not a finite number: {float(arr[bad])}")
    return arr


def broadcast_vector(value: ArrayLike, size: int, name: str) -> np.ndarray:
    """Broadcast a scalar or a ``(size,)`` array of settings to a float vector.

    Settings may be ``+inf``/``-inf`` (no limit) but never NaN.
    """
    arr = np.array(value, dtype=float, copy=True)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise DimensionError(f"{name} must be a scalar or have shape ({size},), got {arr.shape}")
    if np.isnan(arr).any():
        raise ParameterError(f"{name} must not contain NaN, got {arr.tolist()}")
    return arr


def as_matrix_stack(value: ArrayLike, rows: int, cols: int, name: str) -> np.ndarray:
    """Return a finite ``(count, rows, cols)`` float array (a list of matrices)."""
    arr = np.array(value, dtype=float, copy=True)
    if arr.ndim != 3 or arr.shape[1:] != (rows, cols) or arr.shape[0] < 1:
        raise DimensionError(
            f"{name} must have shape (order >= 1, {rows}, {cols}), got {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise ParameterError(f"{name} must contain only finite numbers")
    return arr


def positive_int(value: int, name: str, minimum: int = 1) -> int:
    """Return ``value`` as an int ``>= minimum`` or raise :class:`ParameterError`."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ParameterError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ParameterError(f"{name} must be >= {minimum}, got {value}")
    return int(value)
