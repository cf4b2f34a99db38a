"""Closed-loop stability of the law (28) as a function of the prediction horizon.

With the input held constant over the horizon, the law of eq. (28) is a fixed linear
feedback of the model's state for a given model, driver and horizon ``Np``. Placing the
model itself in the loop (the nominal closed loop: plant = model) gives a linear map of
the stacked state ``z(k) = [y(k) .. y(k-L+1) | u(k-1) .. u(k-m+1)]`` to ``z(k+1)``; its
spectral radius tells whether the nominal loop is stable. The setpoint is constant and
taken as 0 (an affine shift does not change the eigenvalues). On a non-minimum-phase plant
short horizons place a closed-loop pole on the unstable zero; a long enough horizon with
a held input is stable for an open-loop stable plant (the "stable horizon" results the
paper cites as [19]). :func:`choose_stable_horizon` returns the shortest one with margin.

For ``incremental=True`` the model is an increments model (the controller's
``offset="delta"``); it is expanded to the absolute model of orders ``n+1, m+1``
(:func:`~apc_gateway.control.arx.incremental_to_absolute`) and the input history is kept
as increments ``Du(k-1) .. Du(k-m+1)``: the expanded model does not see the input level,
which in absolute coordinates is a decoupled mode at ``z = 1``, not a loop property.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from ._checks import positive_int
from .arx import ArxModel, incremental_to_absolute
from .driver import DriverBlock
from .errors import DimensionError, ParameterError
from .prediction import HorizonPredictor

__all__ = ["choose_stable_horizon", "closed_loop_matrix", "closed_loop_spectral_radius"]


def _absolute(model: ArxModel, incremental: bool) -> ArxModel:
    if incremental:
        return ArxModel(*incremental_to_absolute(model.A, model.B))
    return ArxModel(model.A, model.B)


def _coefficients(mdl: ArxModel, Np: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``E^(Np)`` (na, r, r), ``G^(Np)`` (ma, r, s) and ``H`` by the companion recursion."""
    r, s, na, ma = mdl.r, mdl.s, mdl.n, mdl.m
    pred = HorizonPredictor(r, s, na, ma, Np)
    pred.update(mdl.parameter_matrix())
    K = pred.K
    E = K[:, : r * na].reshape(r, na, r).transpose(1, 0, 2)
    G = K[:, r * na :].reshape(r, ma, s).transpose(1, 0, 2)
    return E, G, pred.H.copy()


def closed_loop_matrix(
    model: ArxModel, horizon: int, driver: DriverBlock, *, incremental: bool = False
) -> np.ndarray:
    """Return the nominal closed-loop state matrix of the law (28) at horizon ``Np``.

    Parameters
    ----------
    model : ArxModel
        The model (no constant term is used); an increments model if ``incremental``.
    horizon : int
        ``Np >= 1``; must equal ``driver.horizon``.
    driver : DriverBlock
        Supplies ``phi`` of eq. (29) (the setpoint terms vanish for ``y_sp = 0``).
    incremental : bool
        The model is an increments model (``offset="delta"``), see the module notes.

    Returns
    -------
    ndarray, shape (nz, nz)
        ``z(k+1) = Acl z(k)``.
    """
    Np = positive_int(horizon, "horizon")
    if driver.horizon != Np or driver.r != model.r:
        raise DimensionError(
            f"driver is for horizon {driver.horizon} and {driver.r} outputs, need {Np} and "
            f"{model.r}"
        )
    mdl = _absolute(model, incremental)
    r, s, na, ma = mdl.r, mdl.s, mdl.n, mdl.m
    E, G, H = _coefficients(mdl, Np)
    W = np.linalg.pinv(H)
    phi = driver.phi  # (r, p)
    L = max(na, driver.p)
    nu = ma - 1 - int(incremental)  # stored lags: u(k-1).. or Du(k-1)..Du(k-m+1)
    nz = r * L + s * nu

    def one_step(z: np.ndarray) -> np.ndarray:
        y = z[: r * L].reshape(L, r)  # y(k), y(k-1), ...
        stored = z[r * L :].reshape(nu, s) if nu else np.zeros((0, s))
        if incremental:  # u(k-1) = 0 is a free reference level: u(k-j) = -sum Du
            u_past = np.zeros((ma, s))  # u(k-1) .. u(k-ma); the last is not used
            for j in range(1, ma - 1):
                u_past[j] = u_past[j - 1] - stored[j - 1]
        else:  # stored = u(k-1) .. u(k-ma+1)
            u_past = np.zeros((ma, s))
            u_past[:nu] = stored
        desired = np.einsum("ij,ji->i", phi, y[: driver.p])
        free = np.einsum("irc,ic->r", E, y[:na])
        if ma > 1:
            free = free + np.einsum("irc,ic->r", G[1:], u_past[: ma - 1])
        u = W @ (desired - free)
        # y(k+1) from the (absolute) model with u(k) = u
        u_hist = np.vstack([u, u_past[: ma - 1]])  # u(k), u(k-1), ..., u(k-ma+1)
        y_next = np.einsum("irc,ic->r", mdl.A, y[:na]) + np.einsum("irc,ic->r", mdl.B, u_hist)
        y_new = np.vstack([y_next, y[:-1]])
        if incremental:
            du = np.vstack([u - u_past[0], stored[:-1]]) if nu else np.zeros((0, s))
            return np.concatenate([y_new.ravel(), du.ravel()])
        new_u = u_hist[:nu]
        return np.concatenate([y_new.ravel(), new_u.ravel()])

    basis = np.eye(nz)
    return np.column_stack([one_step(basis[:, i]) for i in range(nz)])


def closed_loop_spectral_radius(
    model: ArxModel, horizon: int, driver: DriverBlock, *, incremental: bool = False
) -> float:
    """Spectral radius of :func:`closed_loop_matrix` (``< 1``: nominal loop stable)."""
    Acl = closed_loop_matrix(model, horizon, driver, incremental=incremental)
    return float(np.max(np.abs(np.linalg.eigvals(Acl)), initial=0.0))


def choose_stable_horizon(
    model: ArxModel,
    candidates: Iterable[int] = range(1, 31),
    driver_factory: Callable[[int], DriverBlock] | None = None,
    margin: float = 0.02,
    *,
    incremental: bool = False,
    min_rcond: float = 0.0,
) -> int:
    """Return the smallest candidate horizon whose nominal closed loop has radius < 1 - margin.

    Parameters
    ----------
    model : ArxModel
        As for :func:`closed_loop_matrix`.
    candidates : iterable of int
        Horizons to try, in increasing order of preference (tried sorted ascending).
    driver_factory : callable, optional
        ``horizon -> DriverBlock``; required (the driver depends on the horizon).
    margin : float
        Stability margin in ``[0, 1)``.
    incremental : bool
        The model is an increments model (``offset="delta"``).
    min_rcond : float
        Also skip horizons whose ``H`` has ``sigma_min / sigma_max`` below this. On a
        non-minimum-phase plant ``det H`` changes sign at some horizon; just past it the
        nominal loop is stable but ``H`` is nearly singular, so the law's gain is huge and
        the inputs saturate. ``0`` (default) applies the spectral-radius test only.

    Raises
    ------
    ParameterError
        If no candidate is stable with the margin (the message lists the radii).
    """
    if driver_factory is None:
        raise ParameterError("driver_factory is required: the driver depends on the horizon")
    if not (0.0 <= margin < 1.0):
        raise ParameterError(f"margin must be in [0, 1), got {margin!r}")
    radii: dict[int, float] = {}
    for Np in sorted(positive_int(c, "horizon") for c in candidates):
        if min_rcond > 0.0:
            H = _coefficients(_absolute(model, incremental), Np)[2]
            sig = np.linalg.svd(H, compute_uv=False)
            if not sig[0] > 0.0 or sig[-1] / sig[0] < min_rcond:
                continue
        rho = closed_loop_spectral_radius(model, Np, driver_factory(Np), incremental=incremental)
        radii[Np] = rho
        if rho < 1.0 - margin:
            return Np
    shown = ", ".join(f"{k}: {v:.3f}" for k, v in radii.items())
    raise ParameterError(f"no stable horizon with margin {margin}: radii {{{shown}}}")
