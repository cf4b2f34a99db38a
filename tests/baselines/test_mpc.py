"""Tests of the reference condensed MPC baseline (``apc_gateway.baselines.mpc``)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("osqp")

from apc_gateway.baselines import (
    CondensedMpc,
    MpcError,
    MpcInputError,
    MpcUnavailableError,
    arx_state,
    arx_to_state_space,
)
from plant_emulators.models import (
    DRONE_SAMPLE_TIME,
    DRONE_TRANSFER_FUNCTIONS,
    DroneModel,
)

# Drone oracle tuning: Q = 1 per output (1/m^2 for x, y, z, 1/rad^2 for yaw), R = 1e-3 per
# input move (1/unit^2 of the normalised command). Because the axes are decoupled, only the
# ratio R/Q per axis matters. This is close to the minimum-ISE end: raising R makes the
# overshoot of these near-integrating axes *worse* (the move penalty delays the braking
# reversal: ~4.4 % at R = 1e-2, ~11 % at R = 1, ~24 % at R = 10 on x), while below 1e-3 it
# plateaus at ~3.5 % on x, y -- a floor set by the +-1 command box, independent of the
# horizon (N = 10, 20, 30 give the same response).
DRONE_Q = np.ones(4)
DRONE_R = np.full(4, 1e-3)
DRONE_HORIZON = 10


def true_drone_arx() -> tuple[np.ndarray, np.ndarray]:
    """The drone plant's own coefficients as a MIMO-ARX model, A and B of shape (2, 4, 4)."""
    tfs = DRONE_TRANSFER_FUNCTIONS
    A = np.stack([np.diag([-tf.a1 for tf in tfs]), np.diag([-tf.a2 for tf in tfs])])
    B = np.stack([np.diag([tf.b1 for tf in tfs]), np.diag([tf.b2 for tf in tfs])])
    return A, B


def random_arx(
    rng: np.random.Generator, r: int, s: int, n: int, m: int
) -> tuple[np.ndarray, np.ndarray]:
    """A random MIMO-ARX model whose output recursion is a contraction (stable)."""
    A = rng.standard_normal((n, r, r))
    A *= 0.9 / (n * max(np.linalg.norm(a, 2) for a in A))
    B = rng.standard_normal((m, r, s))
    return A, B


def simulate_arx(
    A: np.ndarray, B: np.ndarray, y_hist: np.ndarray, u_hist: np.ndarray, u_future: np.ndarray
) -> np.ndarray:
    """Run the ARX difference equation directly.

    ``y_hist`` (n, r) = y(k), ..., y(k-n+1); ``u_hist`` (m-1, s) = u(k-1), ..., u(k-m+1);
    ``u_future`` (T, s) = u(k), ..., u(k+T-1). Returns y(k+1), ..., y(k+T), shape (T, r).
    """
    n, m = A.shape[0], B.shape[0]
    ys = list(y_hist)  # newest first
    us = list(u_hist)
    out = []
    for u in u_future:
        us.insert(0, u)  # us[0] = u(t) when computing y(t+1)
        y_next = sum(A[i] @ ys[i] for i in range(n)) + sum(B[i] @ us[i] for i in range(m))
        ys.insert(0, y_next)
        out.append(y_next)
    return np.array(out)


def condensed_cost(
    A: np.ndarray,
    B: np.ndarray,
    y_hist: np.ndarray,
    u_hist: np.ndarray,
    U: np.ndarray,
    yref: np.ndarray,
    u_prev: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    S: np.ndarray,
) -> float:
    """The MPC cost written literally as sums over the horizon (no matrices)."""
    Y = simulate_arx(A, B, y_hist, u_hist, U)
    cost = 0.0
    prev = u_prev
    for j in range(U.shape[0]):
        e = Y[j] - yref[j]
        du = U[j] - prev
        cost += e @ Q @ e + du @ R @ du + U[j] @ S @ U[j]
        prev = U[j]
    return float(cost)


# ----------------------------------------------------------------------------- realisation


@pytest.mark.parametrize("seed", range(8))
def test_state_space_simulation_equals_arx_simulation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    r, s = rng.integers(1, 5, size=2)
    n, m = rng.integers(1, 4, size=2)
    A, B = random_arx(rng, r, s, n, m)
    Phi, Gamma, C = arx_to_state_space(A, B)
    assert Phi.shape == (r * n + s * (m - 1),) * 2
    assert Gamma.shape == (Phi.shape[0], s)
    assert C.shape == (r, Phi.shape[0])

    y_hist = rng.standard_normal((n, r))
    u_hist = rng.standard_normal((m - 1, s))
    u_future = rng.standard_normal((60, s))
    expected = simulate_arx(A, B, y_hist, u_hist, u_future)

    x = arx_state(y_hist, u_hist)
    got = []
    for u in u_future:
        x = Phi @ x + Gamma @ u
        got.append(C @ x)
    np.testing.assert_allclose(np.array(got), expected, rtol=1e-12, atol=1e-12)


def test_arx_state_layout_and_first_order_model() -> None:
    y_hist = np.array([[1.0, 2.0], [3.0, 4.0]])
    u_hist = np.array([[5.0], [6.0]])
    np.testing.assert_array_equal(arx_state(y_hist, u_hist), [1, 2, 3, 4, 5, 6])
    # n = m = 1: the state is y(k) alone.
    Phi, Gamma, C = arx_to_state_space(np.array([[[0.5]]]), np.array([[[2.0]]]))
    np.testing.assert_array_equal(Phi, [[0.5]])
    np.testing.assert_array_equal(Gamma, [[2.0]])
    np.testing.assert_array_equal(C, [[1.0]])
    assert arx_state(np.array([[7.0]]), np.zeros((0, 1))).tolist() == [7.0]


# -------------------------------------------------------------------------- condensed QP


def _random_problem(seed: int, r: int = 3, s: int = 2, n: int = 2, m: int = 3, N: int = 8):
    rng = np.random.default_rng(seed)
    A, B = random_arx(rng, r, s, n, m)
    L = rng.standard_normal((r, r))
    Q = L @ L.T + 0.5 * np.eye(r)  # full SPD matrix
    R = rng.uniform(0.05, 0.5, size=s)  # diagonal as a vector
    S = rng.uniform(0.0, 0.1, size=s)
    y_hist = rng.standard_normal((n, r))
    u_hist = rng.standard_normal((m - 1, s))
    u_prev = u_hist[0] if m > 1 else rng.standard_normal(s)
    yref = rng.standard_normal((N, r))
    return rng, A, B, Q, R, S, y_hist, u_hist, u_prev, yref


def test_hessian_and_gradient_match_the_literal_cost() -> None:
    rng, A, B, Q, R, S, y_hist, u_hist, u_prev, yref = _random_problem(1)
    N, s = yref.shape[0], B.shape[2]
    Phi, Gamma, C = arx_to_state_space(A, B)
    mpc = CondensedMpc(Phi, Gamma, C, horizon=N, Q=Q, R=R, S=S, u_min=-np.inf, u_max=np.inf)
    x = arx_state(y_hist, u_hist)
    q = mpc.gradient(x, yref, u_prev)
    Qm, Rm, Sm = Q, np.diag(R), np.diag(S)

    def cost(U: np.ndarray) -> float:
        return condensed_cost(A, B, y_hist, u_hist, U.reshape(N, s), yref, u_prev, Qm, Rm, Sm)

    # J(U) = U' P U + 2 q' U + const, so grad J / 2 = P U + q; central differences are
    # exact for a quadratic.
    for _ in range(3):
        U = rng.standard_normal(N * s)
        h = 0.5
        grad = np.array([(cost(U + h * e) - cost(U - h * e)) / (4 * h) for e in np.eye(N * s)])
        np.testing.assert_allclose(mpc.P @ U + q, grad, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(mpc.P, mpc.P.T)


def test_prediction_matrices_match_simulation() -> None:
    rng, A, B, Q, R, _, y_hist, u_hist, _, yref = _random_problem(2)
    N, s = yref.shape[0], B.shape[2]
    Phi, Gamma, C = arx_to_state_space(A, B)
    mpc = CondensedMpc(Phi, Gamma, C, horizon=N, Q=Q, R=R, u_min=-1, u_max=1)
    U = rng.standard_normal((N, s))
    expected = simulate_arx(A, B, y_hist, u_hist, U).ravel()
    np.testing.assert_allclose(
        mpc.F @ arx_state(y_hist, u_hist) + mpc.G @ U.ravel(), expected, atol=1e-12
    )


def test_constant_reference_equals_flat_trajectory() -> None:
    _, A, B, Q, R, _, y_hist, u_hist, u_prev, yref = _random_problem(3)
    N = yref.shape[0]
    Phi, Gamma, C = arx_to_state_space(A, B)
    mpc = CondensedMpc(Phi, Gamma, C, horizon=N, Q=Q, R=R, u_min=-1, u_max=1)
    x = arx_state(y_hist, u_hist)
    np.testing.assert_allclose(
        mpc.gradient(x, yref[0], u_prev), mpc.gradient(x, np.tile(yref[0], (N, 1)), u_prev)
    )


@pytest.mark.parametrize("bound", [1e6, np.inf])
def test_unconstrained_solution_equals_least_squares(bound: float) -> None:
    _, A, B, Q, R, S, y_hist, u_hist, u_prev, yref = _random_problem(4)
    N, s = yref.shape[0], B.shape[2]
    Phi, Gamma, C = arx_to_state_space(A, B)
    mpc = CondensedMpc(Phi, Gamma, C, horizon=N, Q=Q, R=R, S=S, u_min=-bound, u_max=bound)
    u0 = mpc.step(arx_state(y_hist, u_hist), yref, u_prev)
    assert mpc.last_solve_status == "solved"

    # Closed form, built without the module's matrices: Y(U) = Y0 + H U from direct ARX
    # simulation, then min ||Lq'(Y - Yref)||^2 + ||sqrt(R)(D U - E u_prev)||^2
    # + ||sqrt(S) U||^2 as one stacked linear least-squares problem.
    zero = np.zeros((N, s))
    y0 = simulate_arx(A, B, y_hist, u_hist, zero).ravel()
    H = np.column_stack(
        [simulate_arx(A, B, y_hist, u_hist, e.reshape(N, s)).ravel() - y0 for e in np.eye(N * s)]
    )
    Wq = np.kron(np.eye(N), np.linalg.cholesky(Q).T)
    Wr = np.kron(np.eye(N), np.diag(np.sqrt(R)))
    Ws = np.kron(np.eye(N), np.diag(np.sqrt(S)))
    D = np.eye(N * s) - np.eye(N * s, k=-s)
    e_prev = np.zeros(N * s)
    e_prev[:s] = u_prev
    lhs = np.vstack([Wq @ H, Wr @ D, Ws])
    rhs = np.concatenate([Wq @ (yref.ravel() - y0), Wr @ e_prev, np.zeros(N * s)])
    u_ls = np.linalg.lstsq(lhs, rhs, rcond=None)[0]

    np.testing.assert_allclose(mpc.last_input_sequence.ravel(), u_ls, atol=1e-4)
    np.testing.assert_allclose(u0, u_ls[:s], atol=1e-4)


# --------------------------------------------------------------------------- constraints


def _drone_mpc(**kwargs) -> CondensedMpc:
    Phi, Gamma, C = arx_to_state_space(*true_drone_arx())
    kwargs.setdefault("u_min", -1.0)
    kwargs.setdefault("u_max", 1.0)
    return CondensedMpc(Phi, Gamma, C, horizon=DRONE_HORIZON, Q=DRONE_Q, R=DRONE_R, **kwargs)


def _closed_loop(mpc: CondensedMpc, ref: np.ndarray, seconds: float):
    plant = DroneModel()
    y_hist = np.zeros((2, 4))
    u_prev = np.zeros(4)
    ys, us = [], []
    for _ in range(round(seconds / DRONE_SAMPLE_TIME)):
        u = mpc.step(arx_state(y_hist, u_prev[None, :]), ref, u_prev)
        assert np.all(np.isfinite(u))
        y = plant.step(u)
        y_hist = np.vstack([y, y_hist[0]])
        u_prev = u
        ys.append(y)
        us.append(u)
    return np.array(ys), np.array(us)


def test_box_holds_and_large_step_saturates() -> None:
    mpc = _drone_mpc()
    ref = np.array([10.0, -10.0, 5.0, 5.0])
    _, us = _closed_loop(mpc, ref, 3.0)
    assert np.all(us <= 1.0 + 1e-6)
    assert np.all(us >= -1.0 - 1e-6)
    # The first move is saturated towards the setpoint on every axis (to OSQP's eps = 1e-5:
    # the iterate approaches an active bound from inside, so it can stop ~1e-5 short).
    np.testing.assert_allclose(us[0], [1.0, -1.0, 1.0, 1.0], atol=1e-4)
    assert np.mean(np.abs(us) >= 1.0 - 1e-4) > 0.2
    # The whole planned sequence respects the box up to OSQP's tolerance.
    plan = mpc.last_input_sequence
    assert np.all(np.abs(plan) <= 1.0 + 1e-4)


def test_move_constraints_hold() -> None:
    du_max = np.array([0.1, 0.1, 0.2, 0.05])
    mpc = _drone_mpc(du_max=du_max)
    _, us = _closed_loop(mpc, np.array([1.0, -1.0, 0.5, 0.5]), 4.0)
    moves = np.abs(np.diff(np.vstack([np.zeros(4), us]), axis=0))
    assert np.all(moves <= du_max + 1e-4)
    assert np.any(np.isclose(moves, du_max, atol=1e-4))  # the move limit was active
    assert np.all(np.abs(us) <= 1.0 + 1e-6)


def test_infeasible_problem_raises_and_recovers() -> None:
    mpc = _drone_mpc(du_max=0.1)
    x = np.zeros(12)
    with pytest.raises(MpcError, match="infeasible"):
        mpc.step(x, np.ones(4), np.full(4, 5.0))  # |u - u_prev| <= 0.1 cannot reach the box
    assert "infeasible" in mpc.last_solve_status
    u = mpc.step(x, np.ones(4), np.zeros(4))
    assert mpc.last_solve_status == "solved"
    np.testing.assert_allclose(u, 0.1, atol=1e-4)  # the move limit is active


def test_public_osqp_path_gives_the_same_moves() -> None:
    fast = _drone_mpc()
    slow = _drone_mpc()
    slow._raw = None  # force the public OSQP.update/warm_start/solve path
    ref = np.array([1.0, -1.0, 0.5, 0.5])
    _, us_fast = _closed_loop(fast, ref, 2.0)
    _, us_slow = _closed_loop(slow, ref, 2.0)
    np.testing.assert_allclose(us_fast, us_slow, atol=1e-9)


# ------------------------------------------------------------------- drone closed loop


def test_drone_step_response_settles_without_overshoot() -> None:
    ref = np.array([1.0, -1.0, 0.5, 0.5])  # x (m), y (m), z (m), yaw (rad)
    mpc = _drone_mpc()
    ys, us = _closed_loop(mpc, ref, 20.0)
    t = DRONE_SAMPLE_TIME * np.arange(1, len(ys) + 1)
    err = np.abs(ys - ref) / np.abs(ref)
    for axis in range(4):
        outside = np.flatnonzero(err[:, axis] > 0.02)
        settling = t[outside[-1] + 1] if outside.size else 0.0
        assert settling <= 15.0, (axis, settling)
        overshoot = np.max((ys[:, axis] - ref[axis]) * np.sign(ref[axis])) / abs(ref[axis])
        assert overshoot < 0.05, (axis, overshoot)
    np.testing.assert_allclose(ys[-1], ref, atol=1e-3)
    assert np.all(np.abs(us) <= 1.0 + 1e-6)


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"Phi": np.zeros((3, 2))}, "Phi"),
        ({"Gamma": np.zeros((5, 4))}, "Gamma"),
        ({"C": np.zeros((4, 5))}, "C must"),
        ({"horizon": 0}, "horizon"),
        ({"horizon": 2.5}, "horizon"),
        ({"Q": np.ones(3)}, "Q"),
        ({"Q": np.ones((4, 3))}, "Q"),
        ({"Q": -np.ones(4)}, "Q"),
        ({"R": np.ones((4, 4, 1))}, "R"),
        ({"R": np.array([[1.0, 2.0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])}, "R"),
        ({"u_min": np.zeros(3)}, "u_min"),
        ({"u_min": 2.0}, "u_min must be <= u_max"),
        ({"u_max": [np.nan] * 4}, "u_max"),
        ({"du_max": -1.0}, "du_max"),
        ({"du_max": np.ones(5)}, "du_max"),
        ({"eps": 0.0}, "eps"),
        ({"max_iter": 0}, "max_iter"),
        ({"osqp_settings": {"no_such_setting": 1}}, "no_such_setting"),
    ],
)
def test_bad_constructor_arguments(kwargs: dict, match: str) -> None:
    Phi, Gamma, C = arx_to_state_space(*true_drone_arx())
    args = {
        "Phi": Phi,
        "Gamma": Gamma,
        "C": C,
        "horizon": 10,
        "Q": DRONE_Q,
        "R": DRONE_R,
        "u_min": -1.0,
        "u_max": 1.0,
    }
    args.update(kwargs)
    phi, gamma, c = args.pop("Phi"), args.pop("Gamma"), args.pop("C")
    with pytest.raises(ValueError, match=match) as info:
        CondensedMpc(phi, gamma, c, **args)
    assert isinstance(info.value, MpcInputError)


@pytest.mark.parametrize(
    ("x", "yref", "u_prev", "match"),
    [
        (np.zeros(11), np.zeros(4), np.zeros(4), r"x must have shape \(12,\)"),
        (np.zeros((12, 1)), np.zeros(4), np.zeros(4), "x must"),
        (np.zeros(12), np.zeros(3), np.zeros(4), r"yref must have shape \(4,\) or \(10, 4\)"),
        (np.zeros(12), np.zeros((9, 4)), np.zeros(4), "yref"),
        (np.zeros(12), np.zeros(4), np.zeros(5), "u_prev"),
        (np.full(12, np.nan), np.zeros(4), np.zeros(4), "finite"),
        (np.zeros(12), np.array([np.inf, 0, 0, 0]), np.zeros(4), "finite"),
    ],
)
def test_bad_step_arguments(x, yref, u_prev, match: str) -> None:
    mpc = _drone_mpc()
    with pytest.raises(MpcInputError, match=match):
        mpc.step(x, yref, u_prev)
    assert isinstance(MpcInputError("x"), ValueError)


@pytest.mark.parametrize(
    ("A", "B", "match"),
    [
        (np.zeros((2, 3)), np.zeros((1, 3, 1)), "A must"),
        (np.zeros((0, 2, 2)), np.zeros((1, 2, 1)), "A must"),
        (np.zeros((1, 2, 3)), np.zeros((1, 2, 1)), "A must"),
        (np.zeros((1, 2, 2)), np.zeros((1, 3, 1)), "B must"),
        (np.zeros((1, 2, 2)), np.zeros((0, 2, 1)), "B must"),
        (np.full((1, 2, 2), np.nan), np.zeros((1, 2, 1)), "finite"),
    ],
)
def test_bad_arx_model(A, B, match: str) -> None:
    with pytest.raises(MpcInputError, match=match):
        arx_to_state_space(A, B)


def test_bad_arx_state_histories() -> None:
    with pytest.raises(MpcInputError, match="y_hist"):
        arx_state(np.zeros(4), np.zeros((1, 4)))
    with pytest.raises(MpcInputError, match="u_hist"):
        arx_state(np.zeros((2, 4)), np.zeros(4))


def test_missing_osqp_gives_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "osqp", None)  # makes `import osqp` raise ImportError
    Phi, Gamma, C = arx_to_state_space(*true_drone_arx())
    with pytest.raises(MpcUnavailableError, match=r"pip install 'apc-gateway\[bench\]'"):
        CondensedMpc(Phi, Gamma, C, horizon=10, Q=1.0, R=1.0, u_min=-1, u_max=1)
    assert issubclass(MpcUnavailableError, ImportError)
