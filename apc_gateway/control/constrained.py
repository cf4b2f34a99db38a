"""Input limits inside the law: the saturation-aware re-solve and the constraint-aware driver.

The law of eq. (28) gives the input ``u`` held over the horizon. All its forms (exact,
least squares, minimum move, damped) are affine in the desired output::

    u(y_d) = u_prev + F (y_d - y_hold),    y_hold = free + H u_prev

where ``y_hold`` is the predicted output ``y^(k+Np)`` with the input held at its last
value and ``F`` the law's gain (``H^-1`` for a square well-conditioned ``H``). This
module adds the actuator limits to that law in two ways.

Saturation-aware law (:func:`bounded_law`)
    When ``u`` leaves the box of the sample (range limits intersected with the rate limits
    around ``u_prev``), the law is solved again as the bounded weighted least-squares
    problem::

        min ||P (H u - rhs)||^2 + delta^2 ||u - u_prev||^2,   lo <= u <= hi

    with ``P = diag(priority)``. The inputs that end at a bound are fixed there and the
    free ones are solved for: if enough of them remain (``r <= free``), every output is
    still met and the spare freedom (``r < s``) is used first, with the smallest move;
    otherwise the outputs with the lower priority weights give way. ``delta`` is tiny
    (``sigma_max(P H) * rcond``) and only makes the solution unique. The solver is the
    primal active-set method for bound-constrained convex quadratic programs (Nocedal and
    Wright, *Numerical Optimization*, 2nd ed., 2006, Algorithm 16.3; the bounded-variable
    least-squares setting of Stark and Parker 1995, Comput. Stat. 10, 129-141), exact in
    a finite number of steps (at most a few for a handful of inputs).

Constraint-aware driver (:func:`approach_scale`)
    The paper's future work: the desired trajectory is formed with the actuator limits in
    mind. The driver's trajectory starts at the measured output ``y(k)``; for the outputs
    that ask for it, its approach ``y_d0 - y(k)`` is scaled by the largest ``beta`` in
    ``[0, 1]`` for which the law's input stays inside the box shrunk by a margin, so the
    outputs approach their setpoints more slowly (and brake in time) instead of the
    actuators saturating. With the input held over the horizon, the box of ``u(k)`` is
    the whole predicted input. This only applies where a feasible trajectory exists
    (:func:`steady_state_reachable`: the model's steady-state input for the setpoints is
    inside the shrunk range, and holding the outputs is feasible); otherwise the
    setpoints cannot all be reached and the saturation-aware law decides with the
    priorities.
"""

from __future__ import annotations

import numpy as np

from .limits import ActuatorLimits

__all__ = [
    "BoundedSolution",
    "approach_scale",
    "at_limits",
    "bounded_law",
    "input_box",
    "range_box",
    "steady_state_reachable",
]


def range_box(limits: ActuatorLimits, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The range limits shrunk by ``margin`` of their width at each end, ``(lo, hi)``."""
    u_min = np.asarray(limits.u_min, dtype=float)
    u_max = np.asarray(limits.u_max, dtype=float)
    width = u_max - u_min
    finite = np.isfinite(width)
    shrink = np.zeros_like(width)
    shrink[finite] = margin * width[finite]
    return u_min + shrink, u_max - shrink


def input_box(
    limits: ActuatorLimits, u_prev: np.ndarray, sample_time: float, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The set of inputs reachable at this sample, ``(lo, hi)`` each of shape ``(s,)``.

    Range limits intersected with the rate limits around ``u_prev`` (applied as
    :meth:`ActuatorLimits.apply` does: the rate first, the range last, so the box is
    never empty). ``margin`` in ``[0, 0.5)`` shrinks the range by that fraction of its
    width at each end and the rate step by that fraction (infinite limits stay infinite).
    """
    u_min, u_max = range_box(limits, margin)
    step = np.asarray(limits.rate_max, dtype=float) * sample_time * (1.0 - margin)
    lo = np.minimum(np.maximum(u_prev - step, u_min), u_max)
    hi = np.minimum(np.maximum(u_prev + step, u_min), u_max)
    return lo, hi


def at_limits(
    u: np.ndarray, u_prev: np.ndarray, limits: ActuatorLimits, sample_time: float
) -> np.ndarray:
    """Inputs at a limit: on a range bound or moved by a full rate step, shape ``(s,)``.

    The tolerance is ``1e-9`` of the range width (or of the rate step).
    """
    u_min = np.asarray(limits.u_min, dtype=float)
    u_max = np.asarray(limits.u_max, dtype=float)
    width = np.where(np.isfinite(u_max - u_min), u_max - u_min, 1.0)
    tol = 1e-9 * width
    step = np.asarray(limits.rate_max, dtype=float) * sample_time
    rate = np.isfinite(step) & (np.abs(u - u_prev) >= step * (1.0 - 1e-9))
    return (u <= u_min + tol) | (u >= u_max - tol) | rate


class BoundedSolution:
    """Result of :func:`bounded_law`.

    Attributes
    ----------
    u : ndarray, shape (s,)
        The input, inside the box.
    fixed : ndarray of bool, shape (s,)
        Inputs that ended at a bound (the active set).
    iterations : int
        Active-set iterations used.
    """

    __slots__ = ("fixed", "iterations", "u")

    def __init__(self, u: np.ndarray, fixed: np.ndarray, iterations: int) -> None:
        self.u = u
        self.fixed = fixed
        self.iterations = iterations


def bounded_law(
    H: np.ndarray,
    rhs: np.ndarray,
    u_prev: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    priority: np.ndarray,
    delta: float,
    start: np.ndarray | None = None,
) -> BoundedSolution:
    """Solve the law with the inputs bounded (module documentation), shape ``(s,)``.

    Parameters
    ----------
    H : ndarray, shape (r, s)
    rhs : ndarray, shape (r,)
        ``y_d - free``.
    u_prev : ndarray, shape (s,)
        Last applied input (the anchor of the move term).
    lo, hi : ndarray, shape (s,)
        Bounds, ``lo <= hi``.
    priority : ndarray, shape (r,)
        Positive weights of the outputs' residuals.
    delta : float
        Move weight ``> 0``.
    start : ndarray, shape (s,), optional
        Starting point (it is clipped into the box); ``u_prev`` clipped by default.
    """
    s = H.shape[1]
    J = np.vstack([priority[:, None] * H, delta * np.eye(s)])
    b = np.concatenate([priority * rhs, delta * u_prev])
    u = np.clip(u_prev if start is None else start, lo, hi)
    at_lo = (u <= lo) & (lo < hi)
    at_hi = (u >= hi) & (lo < hi)
    pinned = lo >= hi  # a degenerate box: the input has one value
    work = at_lo | at_hi | pinned
    iterations = 0
    while iterations < 4 * s + 8:
        iterations += 1
        free = ~work
        p = np.zeros(s)
        if free.any():
            Jf = J[:, free]
            res = b - J @ u
            p[free] = np.linalg.lstsq(Jf, res, rcond=None)[0]
        if np.max(np.abs(p), initial=0.0) <= 1e-12 * (1.0 + np.max(np.abs(u))):
            g = J.T @ (J @ u - b)  # gradient / 2
            lam = np.where(at_lo, g, np.where(at_hi, -g, 0.0))
            lam[pinned] = 0.0
            j = int(np.argmin(lam))
            if lam[j] >= -1e-12 * (1.0 + float(np.max(np.abs(g)))):
                break
            at_lo[j] = at_hi[j] = work[j] = False
            continue
        # longest feasible step along p
        alpha, block, to_hi = 1.0, -1, False
        for i in np.flatnonzero(free):
            if p[i] > 0.0 and u[i] + p[i] > hi[i]:
                a = (hi[i] - u[i]) / p[i]
                if a < alpha:
                    alpha, block, to_hi = a, int(i), True
            elif p[i] < 0.0 and u[i] + p[i] < lo[i]:
                a = (lo[i] - u[i]) / p[i]
                if a < alpha:
                    alpha, block, to_hi = a, int(i), False
        u = u + alpha * p
        if block >= 0:
            u[block] = hi[block] if to_hi else lo[block]
            work[block] = True
            at_hi[block], at_lo[block] = to_hi, not to_hi
    return BoundedSolution(np.clip(u, lo, hi), work.copy(), iterations)


def _interval_scale(
    u_base: np.ndarray, du: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> float | None:
    """Largest ``a`` in ``[0, 1]`` with ``lo <= u_base + a du <= hi`` where ``du != 0``.

    Inputs that ``du`` does not move are left to the other outputs; ``None`` if no ``a``.
    """
    a_lo, a_hi = 0.0, 1.0
    for ub, d, lb, hb in zip(u_base, du, lo, hi, strict=True):
        if d > 0.0:
            a_lo, a_hi = max(a_lo, (lb - ub) / d), min(a_hi, (hb - ub) / d)
        elif d < 0.0:
            a_lo, a_hi = max(a_lo, (hb - ub) / d), min(a_hi, (lb - ub) / d)
    return None if a_lo > a_hi else a_hi


def approach_scale(
    F: np.ndarray,
    u_stop: np.ndarray,
    approach: np.ndarray,
    enabled: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
) -> np.ndarray | None:
    """Per-output scales ``beta`` in ``[0, 1]`` of the driver's approach inside the box.

    The desired output is ``y_d = y(k) + beta * (y_d0 - y(k))``: ``beta = 1`` is the
    driver as configured, ``beta -> 0`` asks to hold the output where it is now; the law's
    input is then ``u = u_stop + F (beta * approach)``. Worst input first, the scales of
    the enabled outputs that act on it are lowered together by the largest common factor
    that keeps every input inside ``[lo, hi]``, until the input is inside: outputs that
    share no input are slowed independently (decoupled axes), outputs coupled through an
    input together (the direction of their joint move is kept).

    Parameters
    ----------
    F : ndarray, shape (s, r)
        The law's gain.
    u_stop : ndarray, shape (s,)
        The input for ``beta = 0`` (hold every output at ``y(k)``).
    approach : ndarray, shape (r,)
        ``y_d0 - y(k)`` of the driver as configured.
    enabled : ndarray of bool, shape (r,)
        Outputs whose driver is constraint-aware (the others keep ``beta = 1``).
    lo, hi : ndarray, shape (s,)
        The (shrunk) box of this sample.

    Returns
    -------
    ndarray, shape (r,), or None
        ``None`` when no scales make the input feasible (not even holding the outputs
        where they are): no feasible trajectory, the caller falls back to the law.
    """
    beta = np.ones(approach.shape[0])
    contrib = F * approach[None, :]  # input j's share from output i at beta = 1
    tol = 1e-12 * (1.0 + float(np.max(np.abs(contrib), initial=0.0)))
    for _ in range(2 * F.shape[0] + 1):
        u = u_stop + contrib @ beta
        excess = np.maximum(lo - u, u - hi)
        j = int(np.argmax(excess))
        if excess[j] <= tol:
            return beta
        # the enabled outputs that move the worst input are slowed together
        group = enabled & (beta > 0.0) & (np.abs(contrib[j]) > tol)
        if not group.any():
            return None
        part = contrib[:, group] @ beta[group]
        scale = _interval_scale(u - part, part, lo, hi)
        if scale is None:
            return None
        beta[group] *= scale
    u = u_stop + contrib @ beta
    return beta if np.all(u >= lo - tol) and np.all(u <= hi + tol) else None


def steady_state_reachable(
    gain: np.ndarray | None,
    y: np.ndarray,
    ysp: np.ndarray,
    u_prev: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
) -> bool:
    """Whether the setpoints are reachable at steady state inside ``[lo, hi]`` (first order).

    ``u_ss = u_prev + gain^+ (ysp - y)`` with the model's static gain (least squares for
    ``r > s``, minimum norm for ``r < s``); reachable when every ``u_ss`` is inside the
    range box. ``gain`` is ``None`` for a model without a finite static gain (an
    integrator): any input level holds any output, so the setpoints count as reachable.
    """
    if gain is None:
        return True
    du = np.linalg.lstsq(gain, ysp - y, rcond=None)[0]
    u_ss = u_prev + du
    return bool(np.all(u_ss >= lo) and np.all(u_ss <= hi))
