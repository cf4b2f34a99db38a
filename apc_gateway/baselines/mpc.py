"""Reference constrained linear MPC on a MIMO-ARX model, solved with OSQP.

This is the "best achievable" baseline of the benchmarks: a condensed, warm-started
quadratic-programming MPC on the non-minimal state-space realisation of a MIMO-ARX model.

Model
-----
The MIMO-ARX model with ``r`` outputs, ``s`` inputs, ``n`` output lags and ``m`` input
lags::

    y(k) = sum_{i=1..n} A_i y(k-i) + sum_{i=1..m} B_i u(k-i)

is realised without any identification step (:func:`arx_to_state_space`) as::

    x(k+1) = Phi x(k) + Gamma u(k),   y(k) = C x(k),
    x(k) = [y(k); y(k-1); ...; y(k-n+1); u(k-1); ...; u(k-m+1)],

whose state is made of measured quantities only (:func:`arx_state`), so no observer is
needed.

Optimal control problem
-----------------------
At every sample :class:`CondensedMpc` solves, over the ``N s`` future inputs
``U = [u(k); ...; u(k+N-1)]``::

    min  sum_{j=1..N}   ||y(k+j) - yref(j)||^2_Q
       + sum_{j=0..N-1} ||u(k+j) - u(k+j-1)||^2_R
       + sum_{j=0..N-1} ||u(k+j)||^2_S                       (optional)
    s.t. u_min <= u(k+j) <= u_max,
         |u(k+j) - u(k+j-1)| <= du_max                        (optional)

with ``u(k-1) = u_prev``. With the stacked predictions ``Y = F x(k) + G U``,
``F = [C Phi; C Phi^2; ...; C Phi^N]`` and ``G`` the block-Toeplitz matrix of the Markov
parameters ``C Phi^i Gamma``, and the difference operator ``D`` (``D U - E u_prev`` are the
moves, ``E = [I; 0; ...; 0]``), the cost is, up to a constant and a factor 2,
``1/2 U' P U + q' U`` with::

    P = G' Qbar G + D' Rbar D + Sbar                                  (constant)
    q = G' Qbar (F x(k) - Yref) - D' Rbar E u_prev                    (per sample)

where ``Qbar = blkdiag(Q, ..., Q)`` and likewise ``Rbar``, ``Sbar``. Since
``D' Rbar E = [R; 0; ...; 0]``, the per-sample work is one matrix-vector product with a
precomputed ``(N s, nx + r + s)`` matrix, one OSQP vector update and one warm-started
solve.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

__all__ = [
    "CondensedMpc",
    "MpcError",
    "MpcInputError",
    "MpcUnavailableError",
    "arx_state",
    "arx_to_state_space",
]

_INSTALL_HINT = "pip install 'apc-gateway[bench]'"


class MpcError(RuntimeError):
    """The MPC quadratic program could not be solved (OSQP status not ``solved``)."""


class MpcInputError(ValueError):
    """An MPC model, weight, bound or step argument has the wrong shape or value."""


class MpcUnavailableError(ImportError):
    """The optional dependency ``osqp`` of the MPC baseline is not installed."""


def _float_array(value: ArrayLike, name: str) -> np.ndarray:
    """Convert ``value`` to a float64 array, refusing non-numeric input."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MpcInputError(f"{name} must be a numeric array, got {value!r}") from exc


def _finite(arr: np.ndarray, name: str) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        raise MpcInputError(f"{name} must be finite")
    return arr


def arx_to_state_space(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Realise a MIMO-ARX model as a non-minimal state-space model.

    The model ``y(k) = sum_{i=1..n} A[i-1] y(k-i) + sum_{i=1..m} B[i-1] u(k-i)`` becomes
    ``x(k+1) = Phi x(k) + Gamma u(k)``, ``y(k) = C x(k)`` with the state
    ``x(k) = [y(k); y(k-1); ...; y(k-n+1); u(k-1); ...; u(k-m+1)]`` of dimension
    ``nx = r n + s (m - 1)`` (see :func:`arx_state`).

    Parameters
    ----------
    A : ndarray, shape (n, r, r)
        Output coefficient matrices, ``A[i-1]`` multiplies ``y(k-i)``; ``n >= 1``.
    B : ndarray, shape (m, r, s)
        Input coefficient matrices, ``B[i-1]`` multiplies ``u(k-i)``; ``m >= 1``.

    Returns
    -------
    Phi : ndarray, shape (nx, nx)
        State transition matrix.
    Gamma : ndarray, shape (nx, s)
        Input matrix.
    C : ndarray, shape (r, nx)
        Output matrix, ``[I_r, 0, ..., 0]``.

    Raises
    ------
    MpcInputError
        If the shapes are inconsistent or a coefficient is not finite.
    """
    A = _float_array(A, "A")
    B = _float_array(B, "B")
    if A.ndim != 3 or A.shape[0] < 1 or A.shape[1] != A.shape[2] or A.shape[1] < 1:
        raise MpcInputError(f"A must have shape (n, r, r) with n, r >= 1, got {A.shape}")
    n, r, _ = A.shape
    if B.ndim != 3 or B.shape[0] < 1 or B.shape[1] != r or B.shape[2] < 1:
        raise MpcInputError(
            f"B must have shape (m, r, s) = (m, {r}, s) with m, s >= 1, got {B.shape}"
        )
    _finite(A, "A")
    _finite(B, "B")
    m, _, s = B.shape
    ny = r * n
    nx = ny + s * (m - 1)

    Phi = np.zeros((nx, nx))
    Gamma = np.zeros((nx, s))
    C = np.zeros((r, nx))
    # y(k+1) = sum_i A_i y(k+1-i) + B_1 u(k) + sum_{i>=2} B_i u(k+1-i)
    Phi[:r, :ny] = np.hstack(list(A))
    if m > 1:
        Phi[:r, ny:] = np.hstack(list(B[1:]))
    Gamma[:r] = B[0]
    # y(k), ..., y(k-n+2) shift down by one block.
    Phi[r:ny, : ny - r] = np.eye(ny - r)
    if m > 1:
        # u(k) enters the first input block, u(k-1), ..., u(k-m+3) shift down.
        Gamma[ny : ny + s] = np.eye(s)
        Phi[ny + s :, ny : nx - s] = np.eye(nx - ny - s)
    C[:, :r] = np.eye(r)
    return Phi, Gamma, C


def arx_state(y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
    """Assemble the state ``x(k)`` of :func:`arx_to_state_space` from measured histories.

    Parameters
    ----------
    y_hist : ndarray, shape (n, r)
        Outputs, newest first: ``y(k), y(k-1), ..., y(k-n+1)``.
    u_hist : ndarray, shape (m-1, s)
        Applied inputs, newest first: ``u(k-1), ..., u(k-m+1)``; shape ``(0, s)`` when
        ``m = 1``.

    Returns
    -------
    ndarray, shape (r n + s (m-1),)
        ``[y(k); ...; y(k-n+1); u(k-1); ...; u(k-m+1)]``.

    Raises
    ------
    MpcInputError
        If a history is not two-dimensional or ``y_hist`` is empty.
    """
    y_arr = _float_array(y_hist, "y_hist")
    u_arr = _float_array(u_hist, "u_hist")
    if y_arr.ndim != 2 or y_arr.shape[0] < 1:
        raise MpcInputError(f"y_hist must have shape (n, r) with n >= 1, got {y_arr.shape}")
    if u_arr.ndim != 2:
        raise MpcInputError(f"u_hist must have shape (m-1, s), got {u_arr.shape}")
    return np.concatenate((y_arr.ravel(), u_arr.ravel()))


def _weight(value: ArrayLike, dim: int, name: str) -> np.ndarray:
    """Return a symmetric PSD ``(dim, dim)`` weight from a scalar, vector or matrix."""
    arr = _finite(_float_array(value, name), name)
    if arr.ndim == 0:
        arr = np.full(dim, float(arr))
    if arr.ndim == 1:
        if arr.shape != (dim,):
            raise MpcInputError(f"{name} as a vector must have shape ({dim},), got {arr.shape}")
        if np.any(arr < 0.0):
            raise MpcInputError(f"{name} must be nonnegative, got {arr.tolist()}")
        return np.diag(arr)
    if arr.shape != (dim, dim):
        raise MpcInputError(
            f"{name} must be a scalar, a ({dim},) vector or a ({dim}, {dim}) matrix, "
            f"got shape {arr.shape}"
        )
    if not np.allclose(arr, arr.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(arr).max())):
        raise MpcInputError(f"{name} must be symmetric")
    arr = 0.5 * (arr + arr.T)
    if np.linalg.eigvalsh(arr).min() < -1e-10 * max(1.0, np.abs(arr).max()):
        raise MpcInputError(f"{name} must be positive semidefinite")
    return arr


def _bound(value: ArrayLike, dim: int, name: str) -> np.ndarray:
    """Return a ``(dim,)`` bound from a scalar or vector; infinities allowed, NaN refused."""
    arr = _float_array(value, name)
    if arr.ndim == 0:
        arr = np.full(dim, float(arr))
    if arr.shape != (dim,):
        raise MpcInputError(f"{name} must be a scalar or have shape ({dim},), got {arr.shape}")
    if np.any(np.isnan(arr)):
        raise MpcInputError(f"{name} must not contain NaN")
    return arr.copy()


class CondensedMpc:
    """Condensed constrained linear MPC solved by OSQP, warm-started from the shifted plan.

    Solves the problem of the module docstring with the ``N s`` future inputs as the only
    decision variables. ``P`` and the constraint matrix are set up once; each
    :meth:`step` updates ``q`` (and, with ``du_max``, the bounds of the first move, which
    depend on ``u_prev``) and solves, warm-started from the previous optimal input
    sequence and constraint duals shifted by one sample.

    Parameters
    ----------
    Phi : ndarray, shape (nx, nx)
        State transition matrix.
    Gamma : ndarray, shape (nx, s)
        Input matrix.
    C : ndarray, shape (r, nx)
        Output matrix.
    horizon : int
        Prediction and control horizon ``N >= 1``, in samples.
    Q : array_like, shape () or (r,) or (r, r)
        Output tracking weight (per squared output unit): scalar, diagonal or full
        symmetric positive semidefinite matrix.
    R : array_like, shape () or (s,) or (s, s)
        Input-move weight (per squared input unit), same forms as ``Q``.
    u_min, u_max : array_like, shape () or (s,)
        Input box, in input units; ``-inf``/``inf`` entries leave an input unbounded.
    du_max : array_like, shape () or (s,), optional
        Bound on ``|u(k+j) - u(k+j-1)|`` per sample, in input units; ``inf`` entries leave a
        move unbounded. ``None`` (default) for no move constraints.
    S : array_like, shape () or (s,) or (s, s), optional
        Input-level weight (per squared input unit). ``None`` (default) for none.
    eps : float
        OSQP absolute and relative tolerance (``eps_abs = eps_rel``).
    max_iter : int
        OSQP iteration limit per sample.
    osqp_settings : mapping, optional
        Further OSQP 1.x settings (names as in ``OSQP.setup``), overriding the defaults
        ``polishing=False``, ``warm_starting=True``, ``verbose=False`` and
        ``check_termination=10``. OSQP's own default of 25 makes every warm-started solve
        run at least 25 iterations, about twice the time of a settled drone sample here;
        checking every 10 gave the best mean and tail times in closed loop.
    direct_solver : bool
        Drive OSQP's compiled solver object directly (a private attribute of
        ``osqp.OSQP``, used only when it has the expected methods) instead of the public
        ``update``/``warm_start``/``solve``, whose wrapper costs about 8 us per sample.
        ``False`` measures the MPC as the public API delivers it.

    Attributes
    ----------
    F : ndarray, shape (N r, nx)
        Free-response matrix ``[C Phi; ...; C Phi^N]`` (read-only).
    G : ndarray, shape (N r, N s)
        Forced-response block-Toeplitz matrix, block ``(j, i) = C Phi^(j-i) Gamma`` for
        ``i <= j`` (read-only).
    P : ndarray, shape (N s, N s)
        Dense QP Hessian ``G' Qbar G + D' Rbar D + Sbar`` (read-only).
    last_solve_status : str
        OSQP status text of the latest solve (``"solved"``, ``"solved inaccurate"``, ...);
        ``"unsolved"`` before the first one.
    last_iterations : int
        ADMM iterations of the latest solve.

    Raises
    ------
    MpcUnavailableError
        If ``osqp`` is not installed.
    MpcInputError
        If a shape or value is inconsistent.

    Notes
    -----
    The returned first move is clipped to ``[u_min, u_max]``: OSQP satisfies the
    constraints only up to its primal residual (of the order of ``eps``), which would
    otherwise leak slightly out of the box. An infeasible problem (e.g. ``u_prev`` further
    than ``du_max`` from the box) raises :class:`MpcError`.
    """

    def __init__(
        self,
        Phi: np.ndarray,
        Gamma: np.ndarray,
        C: np.ndarray,
        *,
        horizon: int,
        Q: ArrayLike,
        R: ArrayLike,
        u_min: ArrayLike,
        u_max: ArrayLike,
        du_max: ArrayLike | None = None,
        S: ArrayLike | None = None,
        eps: float = 1e-5,
        max_iter: int = 4000,
        osqp_settings: Mapping[str, Any] | None = None,
        direct_solver: bool = True,
    ) -> None:
        try:
            import osqp
        except ImportError as exc:
            raise MpcUnavailableError(
                f"CondensedMpc needs the optional QP solver osqp: {_INSTALL_HINT}"
            ) from exc

        Phi = _finite(_float_array(Phi, "Phi"), "Phi")
        Gamma = _finite(_float_array(Gamma, "Gamma"), "Gamma")
        C = _finite(_float_array(C, "C"), "C")
        if Phi.ndim != 2 or Phi.shape[0] != Phi.shape[1] or Phi.shape[0] < 1:
            raise MpcInputError(f"Phi must be square (nx, nx) with nx >= 1, got {Phi.shape}")
        nx = Phi.shape[0]
        if Gamma.ndim != 2 or Gamma.shape[0] != nx or Gamma.shape[1] < 1:
            raise MpcInputError(f"Gamma must have shape ({nx}, s) with s >= 1, got {Gamma.shape}")
        if C.ndim != 2 or C.shape[1] != nx or C.shape[0] < 1:
            raise MpcInputError(f"C must have shape (r, {nx}) with r >= 1, got {C.shape}")
        if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
            raise MpcInputError(f"horizon must be an integer >= 1, got {horizon!r}")
        if not (isinstance(eps, float | int) and np.isfinite(eps) and eps > 0.0):
            raise MpcInputError(f"eps must be a positive finite number, got {eps!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
            raise MpcInputError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        s = Gamma.shape[1]
        r = C.shape[0]
        N = int(horizon)
        Qm = _weight(Q, r, "Q")
        Rm = _weight(R, s, "R")
        Sm = np.zeros((s, s)) if S is None else _weight(S, s, "S")
        lo = _bound(u_min, s, "u_min")
        hi = _bound(u_max, s, "u_max")
        if np.any(lo > hi):
            raise MpcInputError(f"u_min must be <= u_max, got {lo.tolist()} > {hi.tolist()}")
        du = None
        if du_max is not None:
            du = _bound(du_max, s, "du_max")
            if np.any(du < 0.0):
                raise MpcInputError(f"du_max must be nonnegative, got {du.tolist()}")

        self.nx, self.r, self.s, self.horizon = nx, r, s, N
        self.u_min, self.u_max, self.du_max = lo, hi, du

        # Prediction matrices: Y = F x + G U.
        ns, nr = N * s, N * r
        F = np.empty((nr, nx))
        markov = np.empty((N, r, s))  # markov[i] = C Phi^i Gamma
        c_phi = C.copy()  # C Phi^j
        for j in range(N):
            markov[j] = c_phi @ Gamma
            c_phi = c_phi @ Phi
            F[j * r : (j + 1) * r] = c_phi
        G = np.zeros((nr, ns))
        for j in range(N):
            for i in range(j + 1):
                G[j * r : (j + 1) * r, i * s : (i + 1) * s] = markov[j - i]
        eye_n = np.eye(N)
        q_bar = np.kron(eye_n, Qm)
        r_bar = np.kron(eye_n, Rm)
        D = np.eye(ns) - np.eye(ns, k=-s)
        gq = G.T @ q_bar
        P = gq @ G + D.T @ r_bar @ D + np.kron(eye_n, Sm)
        P = 0.5 * (P + P.T)

        # q = Kx x - Ky Yref - Ku u_prev, stacked as one matrix on z = [x; yref; u_prev].
        k_x = gq @ F
        k_y = gq  # (ns, N r), multiplies the stacked trajectory
        k_yc = k_y.reshape(ns, N, r).sum(axis=1)  # constant yref over the horizon
        k_u = (D.T @ r_bar)[:, :s]  # = [R; 0; ...; 0]
        self._m_const = np.ascontiguousarray(np.hstack((k_x, -k_yc, -k_u)))
        self._m_traj = np.ascontiguousarray(np.hstack((k_x, -k_y, -k_u)))

        # Constraints l <= A U <= u: the input box, then optionally the moves D U.
        a_box = sp.identity(ns, format="csc")
        l_vec = np.tile(lo, N)
        u_vec = np.tile(hi, N)
        if du is not None:
            a_mat = sp.vstack((a_box, sp.csc_matrix(D)), format="csc")
            l_vec = np.concatenate((l_vec, np.tile(-du, N)))
            u_vec = np.concatenate((u_vec, np.tile(du, N)))
        else:
            a_mat = a_box
        # OSQP treats |bounds| >= OSQP_INFTY (1e30) as infinite; clamp once here so that the
        # per-sample bounds never carry inf (the compiled solver is fed directly, see below).
        infty = float(osqp.constant("OSQP_INFTY"))
        self._l0 = np.maximum(l_vec, -infty)
        self._u0 = np.minimum(u_vec, infty)
        self._du_osqp = None if du is None else np.minimum(du, infty)
        self._du_rows = slice(ns, ns + s)

        # Shifted warm start: u(k+1..k+N-1) then repeat the last move; same for the duals.
        shift = np.concatenate((np.arange(s, ns), np.arange(ns - s, ns)))
        self._shift_x = shift
        self._shift_y = shift if du is None else np.concatenate((shift, ns + shift))

        settings: dict[str, Any] = {
            "eps_abs": float(eps),
            "eps_rel": float(eps),
            "max_iter": int(max_iter),
            "polishing": False,
            "warm_starting": True,
            "verbose": False,
            "check_termination": 10,
        }
        settings.update(osqp_settings or {})
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(
                P=sp.csc_matrix(np.triu(P)),
                q=np.zeros(ns),
                A=a_mat,
                l=self._l0,
                u=self._u0,
                **settings,
            )
        except ValueError as exc:  # unknown setting names
            raise MpcInputError(f"OSQP refused the problem or settings: {exc}") from exc
        except osqp.OSQPException as exc:
            raise MpcError(f"OSQP setup failed with error code {exc.args}") from exc
        self._ok_status = frozenset(
            (int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))
        )
        # Hot path: the public ``OSQP.solve`` wrapper rebuilds a namespace of every info field
        # and a derivative cache on each call (~8 us, as much as the ADMM iterations here),
        # so drive the compiled solver it wraps directly when it has the expected methods;
        # otherwise fall back to the public ``update``/``warm_start``/``solve``.
        raw = getattr(self._solver, "_solver", None) if direct_solver else None
        needed = ("update_data_vec", "warm_start", "solve", "info", "solution")
        self._raw: Any = raw if all(hasattr(raw, a) for a in needed) else None

        for mat in (F, G, P):
            mat.flags.writeable = False
        self.F: np.ndarray = F
        self.G: np.ndarray = G
        self.P: np.ndarray = P
        self.last_solve_status: str = "unsolved"
        self.last_iterations: int = 0
        self._x_sol: np.ndarray | None = None
        self._y_sol: np.ndarray | None = None

    @property
    def last_input_sequence(self) -> np.ndarray:
        """Optimal inputs ``u(k), ..., u(k+N-1)`` of the latest solve, shape ``(N, s)``.

        Raw OSQP solution (not clipped to the box). Raises :class:`MpcError` before the
        first successful :meth:`step`.
        """
        if self._x_sol is None:
            raise MpcError("no successful MPC solve yet")
        return self._x_sol.reshape(self.horizon, self.s).copy()

    def reset(self) -> None:
        """Forget the previous solution: the next solve starts from zero primal and dual."""
        self._x_sol = None
        self._y_sol = None
        self._solver.warm_start(x=np.zeros(self._m_const.shape[0]), y=np.zeros(self._l0.size))

    def gradient(self, x: np.ndarray, yref: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Return the QP linear term ``q`` for a state, reference and previous input.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Current state ``x(k)``.
        yref : ndarray, shape (r,) or (N, r)
            Constant reference, or the trajectory ``yref(k+1), ..., yref(k+N)``, in output
            units.
        u_prev : ndarray, shape (s,)
            Input applied at the previous sample ``u(k-1)``, in input units.

        Returns
        -------
        ndarray, shape (N s,)
            ``G' Qbar (F x - Yref) - D' Rbar E u_prev``.
        """
        return self._gradient(x, yref, u_prev)[0]

    def _gradient(
        self, x: np.ndarray, yref: np.ndarray, u_prev: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=np.float64)
        yref = np.asarray(yref, dtype=np.float64)
        u_prev = np.asarray(u_prev, dtype=np.float64)
        if x.shape != (self.nx,):
            raise MpcInputError(f"x must have shape ({self.nx},), got {x.shape}")
        if u_prev.shape != (self.s,):
            raise MpcInputError(f"u_prev must have shape ({self.s},), got {u_prev.shape}")
        if yref.shape == (self.r,):
            mat = self._m_const
        elif yref.shape == (self.horizon, self.r):
            mat = self._m_traj
            yref = yref.ravel()
        else:
            raise MpcInputError(
                f"yref must have shape ({self.r},) or ({self.horizon}, {self.r}), got {yref.shape}"
            )
        z = np.concatenate((x, yref, u_prev))
        if not np.isfinite(z).all():
            raise MpcInputError("x, yref and u_prev must be finite")
        return mat @ z, u_prev

    def step(self, x: np.ndarray, yref: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Solve the MPC problem at the current sample and return the first move.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Current state ``x(k)`` (see :func:`arx_state`).
        yref : ndarray, shape (r,) or (N, r)
            Constant reference, or the trajectory ``yref(k+1), ..., yref(k+N)``, in output
            units.
        u_prev : ndarray, shape (s,)
            Input applied at the previous sample ``u(k-1)``, in input units.

        Returns
        -------
        ndarray, shape (s,)
            ``u(k)``, finite and inside ``[u_min, u_max]``.

        Raises
        ------
        MpcInputError
            On a wrong shape or a non-finite argument.
        MpcError
            If OSQP does not return ``solved`` or ``solved inaccurate`` (e.g. infeasible
            move constraints, iteration limit).
        """
        q, u_prev = self._gradient(x, yref, u_prev)
        lower = upper = None
        if self.du_max is not None:
            lower = self._l0.copy()
            upper = self._u0.copy()
            lower[self._du_rows] = u_prev - self._du_osqp
            upper[self._du_rows] = u_prev + self._du_osqp
        x_ws = y_ws = None
        if self._x_sol is not None:
            x_ws = self._x_sol[self._shift_x]
            y_ws = self._y_sol[self._shift_y]
        raw = self._raw
        if raw is not None:
            raw.update_data_vec(q=q, l=lower, u=upper)
            if x_ws is not None:
                raw.warm_start(x_ws, y_ws)
            raw.solve()
            info = raw.info
            solution = raw.solution
            x_sol, y_sol = solution.x, solution.y
        else:
            solver = self._solver
            solver.update(q=q, l=lower, u=upper)
            if x_ws is not None:
                solver.warm_start(x=x_ws, y=y_ws)
            result = solver.solve(raise_error=False)
            info = result.info
            x_sol, y_sol = result.x, result.y
        self.last_solve_status = info.status
        self.last_iterations = info.iter
        if info.status_val not in self._ok_status or not np.isfinite(x_sol).all():
            self.reset()  # do not warm-start the next sample from a failed iterate
            raise MpcError(f"OSQP failed: status {info.status!r} after {info.iter} iterations")
        self._x_sol = x_sol
        self._y_sol = y_sol
        return np.minimum(np.maximum(x_sol[: self.s], self.u_min), self.u_max)
