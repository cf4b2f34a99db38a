"""Identify a loop's ARX model from data: fit, simulate on held-out data, residual tests.

The model is the controller's: orders ``n``, ``m`` and the offset form of the loop file
(``delta``: the increments model ``Dy(k) = sum A_i Dy(k-i) + sum B_i Du(k-i)``; ``none``:
``y(k) = sum A_i y(k-i) + sum B_i u(k-i)``; ``bias``: the same with a constant, which the
estimator learns online and the prior does not hold).

The fit is linear least squares (eq. (1) as a regression, with a constant unless the
form is ``none``; the increments model shares the absolute model's ``A_i``, ``B_i``, and
the levels carry far more signal than one period's increments), refined by instrumental
variables whose instruments are the outputs the current model simulates from the inputs
(Soderstrom and Stoica, *System Identification*, 1989, ch. 8; the "IV4" idea): sensor
noise on the outputs biases plain least squares, the instruments are uncorrelated with
it. Of the two the one that simulates the estimation data better is kept. The model is
judged by simulation (the controller predicts many steps ahead), never one step:

* fit per output ``100 (1 - |y - y_sim| / |y - mean y|)`` % (NRMSE) on the validation part,
  simulated from the measured outputs before it;
* whiteness of the one-step residuals and their cross-correlation with the inputs,
  lags 1..25, against the 99 % band ``2.58 / sqrt(N)`` (Ljung, *System Identification*,
  2nd ed., 1999, sec. 16.6);
* static gains ``(I - sum A)^-1 sum B`` and time constants ``-T / ln |z|`` of the poles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from apc_gateway.control import ArxModel

from .dataset import IdentData, IdentificationError, min_samples

__all__ = ["Identified", "ResidualTest", "fit_model", "identify", "nrmse", "simulate"]

LAGS = 25
"""Lags of the residual tests."""

_BAND = 2.58
"""99 % two-sided band of a normalised correlation, in units of ``1 / sqrt(N)``."""


@dataclass(frozen=True)
class ResidualTest:
    """One residual correlation test.

    Attributes
    ----------
    worst : float
        Largest normalised |correlation| over the lags.
    bound : float
        The 99 % band ``2.58 / sqrt(N)``.
    outside : int
        Lags outside the band (of :data:`LAGS`, or ``LAGS`` per input).
    passed : bool
        At most one lag in 25 outside (the band lets 1 % through by chance).
    """

    worst: float
    bound: float
    outside: int
    passed: bool


@dataclass
class Identified:
    """An identified model and how well it does.

    Attributes
    ----------
    A : ndarray, shape (n, r, r)
    B : ndarray, shape (m, r, s)
    c : ndarray, shape (r,)
        The constant of the absolute model (the data's operating point; not in the prior).
    n, m : int
    offset : str
    method : str
        ``"least squares"`` or ``"instrumental variables"``.
    fit : ndarray, shape (r,)
        Validation fit per output, % (simulation).
    fit_estimation : ndarray, shape (r,)
        The same on the estimation part.
    whiteness : list of ResidualTest
        Per output.
    cross : list of list of ResidualTest
        Per output, per input.
    gains : ndarray, shape (r, s)
        Static gains, output units per input unit.
    time_constants : ndarray
        Of the poles, s, longest first (oscillatory and fast ones included).
    poles : ndarray
    validation : slice
        The rows of the data validated on.
    y_val, y_sim : ndarray, shape (N_val, r)
        Measured and simulated outputs on the validation part.
    grid : list of dict
        With order selection: every (n, m) tried and its mean validation fit.
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    n: int
    m: int
    offset: str
    method: str
    fit: np.ndarray
    fit_estimation: np.ndarray
    whiteness: list[ResidualTest]
    cross: list[list[ResidualTest]]
    gains: np.ndarray
    time_constants: np.ndarray
    poles: np.ndarray
    validation: slice
    y_val: np.ndarray
    y_sim: np.ndarray
    grid: list[dict[str, Any]] = field(default_factory=list)

    @property
    def finite(self) -> bool:
        """Whether every coefficient is finite."""
        return bool(np.isfinite(self.A).all() and np.isfinite(self.B).all())


# ------------------------------------------------------------------------------ fit
def _regression(z: np.ndarray, w: np.ndarray, n: int, m: int, bias: bool) -> np.ndarray:
    N = z.shape[0]
    start = max(n, m)
    cols = [z[start - i : N - i] for i in range(1, n + 1)]
    cols += [w[start - i : N - i] for i in range(1, m + 1)]
    if bias:
        cols.append(np.ones((N - start, 1)))
    return np.hstack(cols)


def _split(theta: np.ndarray, r: int, s: int, n: int, m: int) -> tuple[np.ndarray, ...]:
    A = np.stack([theta[i * r : (i + 1) * r].T for i in range(n)])
    off = n * r
    B = np.stack([theta[off + i * s : off + (i + 1) * s].T for i in range(m)])
    c = theta[off + m * s] if theta.shape[0] > off + m * s else np.zeros(r)
    return A, B, c


def _sim_regression(
    A: np.ndarray, B: np.ndarray, c: np.ndarray, z: np.ndarray, w: np.ndarray
) -> np.ndarray | None:
    """Simulate the regression model on ``w`` from the first samples of ``z``."""
    n, m = A.shape[0], B.shape[0]
    start = max(n, m)
    out = z.copy()
    with np.errstate(all="ignore"):
        for k in range(start, z.shape[0]):
            acc = c.copy()
            for i in range(n):
                acc = acc + A[i] @ out[k - 1 - i]
            for i in range(m):
                acc = acc + B[i] @ w[k - 1 - i]
            out[k] = acc
    if not np.isfinite(out).all() or np.abs(out).max() > 1e6 * (1 + np.abs(z).max()):
        return None
    return out


def fit_model(
    y: np.ndarray, u: np.ndarray, n: int, m: int, offset: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Fit ``A`` ``(n, r, r)`` and ``B`` ``(m, r, s)`` in the loop's offset form.

    Returns
    -------
    A, B : ndarray
    c : ndarray, shape (r,)
        The constant of the absolute model (zeros for ``offset = "none"``).
    method : str
        Which estimate simulated the data better.
    """
    # The increments model has the A_i, B_i of the absolute model with a constant
    # (difference eq. (1) and the constant drops out): fitted on the levels, where the
    # signal-to-noise ratio is that of the test, not of one period's increment.
    bias = offset != "none"
    z, w = y, u
    r, s = z.shape[1], w.shape[1]
    start = max(n, m)
    Psi = _regression(z, w, n, m, bias)
    target = z[start:]
    try:
        with np.errstate(all="ignore"):  # overflow: judged (non-finite) by the caller
            theta, *_ = np.linalg.lstsq(Psi, target, rcond=None)
    except (np.linalg.LinAlgError, ValueError):
        theta = np.full((Psi.shape[1], r), np.nan)
    candidates = [("least squares", theta)]
    current = theta
    for _ in range(4):  # instruments: the outputs the current model simulates
        A, B, c = _split(current, r, s, n, m)
        zs = _sim_regression(A, B, c, z, w)
        if zs is None:
            break
        Phi = _regression(zs, w, n, m, bias)
        try:
            iv, *_ = np.linalg.lstsq(Phi.T @ Psi, Phi.T @ target, rcond=None)
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(iv).all():
            break
        current = iv
    if current is not theta:
        candidates.append(("instrumental variables", current))
    best: tuple[float, str, np.ndarray] | None = None
    for name, th in candidates:
        A, B, _ = _split(th, r, s, n, m)
        first = max(n, m) + 2
        sim = simulate(A, B, _split(th, r, s, n, m)[2], y, u, first)
        score = -math.inf if sim is None else float(np.mean(nrmse(y[first:], sim)))
        if best is None or score > best[0]:
            best = (score, name, th)
    assert best is not None
    A, B, c = _split(best[2], r, s, n, m)
    return A, B, c, best[1]


# ------------------------------------------------------------------------ judging
def simulate(
    A: np.ndarray, B: np.ndarray, c: np.ndarray, y: np.ndarray, u: np.ndarray, start: int
) -> np.ndarray | None:
    """Simulate ``y(k) = sum A_i y(k-i) + sum B_i u(k-i) + c`` from the outputs before ``start``.

    The increments model of ``offset = "delta"`` has the same ``A_i``, ``B_i``; it is
    simulated as this absolute model with the constant of the fit (its own pole at 1 would
    integrate the noise of the measured initial increments into a level offset).

    Returns
    -------
    ndarray or None
        The simulated ``y[start:]``, shape ``(N - start, r)``; None if it explodes or a
        coefficient is not finite.
    """
    Aa, Ba = A, B
    if not (np.isfinite(A).all() and np.isfinite(B).all() and np.isfinite(c).all()):
        return None
    model = ArxModel(Aa, Ba, np.asarray(c, dtype=float))
    na, ma = Aa.shape[0], Ba.shape[0]
    k = start - 1
    if k - ma < 0 or k - na + 1 < 0:
        raise ValueError(f"start {start} leaves no history for orders {na}, {ma}")
    y_init = y[k - na + 1 : k + 1][::-1]
    u_init = u[k - ma : k][::-1]
    with np.errstate(all="ignore"):
        sim = model.simulate(u[k : y.shape[0] - 1], y_init, u_init)
    if not np.isfinite(sim).all():
        return None
    return sim


def nrmse(y: np.ndarray, y_sim: np.ndarray) -> np.ndarray:
    """Fit per output, % (100: perfect; 0: no better than the mean; can be negative)."""
    err = np.linalg.norm(y - y_sim, axis=0)
    spread = np.linalg.norm(y - y.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * (1.0 - err / np.where(spread > 0, spread, np.nan))


def _corr(a: np.ndarray, b: np.ndarray, lags: range) -> np.ndarray:
    a, b = a - a.mean(), b - b.mean()
    scale = math.sqrt(float(a @ a) * float(b @ b)) or 1.0
    N = a.size
    return np.array([float(a[lag:] @ b[: N - lag]) / scale for lag in lags])


def _test(values: np.ndarray, N: int) -> ResidualTest:
    bound = _BAND / math.sqrt(N)
    outside = int(np.count_nonzero(np.abs(values) > bound))
    allowed = max(1, values.size // LAGS)
    return ResidualTest(float(np.max(np.abs(values))), bound, outside, outside <= allowed)


def _residual_tests(
    A: np.ndarray, B: np.ndarray, c: np.ndarray, y: np.ndarray, u: np.ndarray
) -> tuple[list[ResidualTest], list[list[ResidualTest]]]:
    n, m = A.shape[0], B.shape[0]
    Psi = _regression(y, u, n, m, True)
    theta = np.vstack([*(a.T for a in A), *(b.T for b in B), np.asarray(c)[None, :]])
    e = y[max(n, m) :] - Psi @ theta
    w = u
    ww = w[max(n, m) :]
    N = e.shape[0]
    white = [_test(_corr(e[:, i], e[:, i], range(1, LAGS + 1)), N) for i in range(e.shape[1])]
    cross = [
        [_test(_corr(e[:, i], ww[:, j], range(0, LAGS + 1)), N) for j in range(ww.shape[1])]
        for i in range(e.shape[1])
    ]
    return white, cross


def _time_constants(A: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    model = ArxModel(A, np.zeros((1, A.shape[1], 1)))
    poles = model.poles()
    mags = np.abs(poles)
    with np.errstate(divide="ignore"):
        taus = np.where((mags > 0) & (mags < 1), -T / np.log(np.where(mags > 0, mags, 1)), np.inf)
    order = np.argsort(-taus)
    return taus[order], poles[order]


def identify(
    data: IdentData,
    n: int,
    m: int,
    offset: str,
    *,
    validation: float = 0.3,
    select_orders: bool = False,
    grid: tuple[int, ...] = (1, 2, 3),
) -> Identified:
    """Fit and judge the model on ``data``.

    Parameters
    ----------
    data : IdentData
    n, m : int
        The loop's orders (used as they are unless `select_orders`).
    offset : {"delta", "none", "bias"}
    validation : float
        Share of the rows, at the end, held out for validation (0.1..0.7).
    select_orders : bool
        Choose ``(n, m)`` from ``grid x grid`` by the mean validation fit (the smallest
        total order within 0.5 points of the best).

    Raises
    ------
    IdentificationError
        Too few rows for the split, or no order gives a model that can be simulated.
    """
    if not 0.1 <= validation <= 0.7:
        raise IdentificationError(f"--validation: {validation:g} must be between 0.1 and 0.7")
    y, u = data.y, data.u
    N = y.shape[0]
    split = round(N * (1.0 - validation))
    r, s = y.shape[1], u.shape[1]
    orders = [(a, b) for a in grid for b in grid] if select_orders else [(n, m)]
    tried: list[dict[str, Any]] = []
    results: list[tuple[Any, ...]] = []
    for nn, mm in orders:
        need = min_samples(r, s, nn, mm)
        if split < need * 0.7 or N - split < 3 * (max(nn, mm) + 2):
            raise IdentificationError(
                f"too short: {N} rows leave {split} to fit and {N - split} to validate "
                f"n = {nn}, m = {mm}"
            )
        with np.errstate(over="ignore", invalid="ignore"):  # judged by finiteness below
            A, B, c, method = fit_model(y[:split], u[:split], nn, mm, offset)
            start = split
            sim = simulate(A, B, c, y, u, start) if np.isfinite(A).all() else None
            fit = nrmse(y[start:], sim) if sim is not None else np.full(r, -np.inf)
        score = float(np.mean(fit))
        tried.append({"n": nn, "m": mm, "fit": fit.tolist(), "mean_fit": score})
        results.append((score, nn, mm, A, B, c, method, fit))
    finite = [res for res in results if math.isfinite(res[0])]
    if not finite and not any(
        np.isfinite(res[3]).all() and np.isfinite(res[4]).all() for res in results
    ):
        raise IdentificationError(
            "the fit has non-finite coefficients (the data's numbers overflow the least "
            "squares: check the values and their units): nothing written"
        )
    if not finite:
        raise IdentificationError(
            "no model of these orders can be simulated (it explodes): the data may not "
            "come from a stable plant, or the inputs do not excite it"
        )
    best_score = max(res[0] for res in finite)
    chosen = min(
        (res for res in finite if res[0] >= best_score - 0.5),
        key=lambda res: (res[1] + res[2], -res[0]),
    )
    _, n, m, A, B, c, method, fit = chosen
    if not (np.isfinite(A).all() and np.isfinite(B).all() and np.isfinite(c).all()):
        raise IdentificationError(
            f"the fit of n = {n}, m = {m} has non-finite coefficients: nothing written"
        )
    sim_val = simulate(A, B, c, y, u, split)
    start_est = max(n, m) + 2
    sim_est = simulate(A, B, c, y[:split], u[:split], start_est)
    fit_est = nrmse(y[start_est:split], sim_est) if sim_est is not None else np.full(r, -np.inf)
    back = split - max(n, m)
    white, cross = _residual_tests(A, B, c, y[back:], u[back:])
    taus, poles = _time_constants(A, data.period_s)
    try:
        gains = ArxModel(A, B).dc_gain()
    except np.linalg.LinAlgError:
        gains = np.full((r, s), np.inf)
    assert sim_val is not None
    return Identified(
        A=A,
        B=B,
        c=np.asarray(c, dtype=float),
        n=n,
        m=m,
        offset=offset,
        method=method,
        fit=fit,
        fit_estimation=fit_est,
        whiteness=white,
        cross=cross,
        gains=gains,
        time_constants=taus,
        poles=poles,
        validation=slice(split, N),
        y_val=y[split:],
        y_sim=sim_val,
        grid=tried if select_orders else [],
    )
