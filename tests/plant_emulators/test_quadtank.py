"""Tests of the nonlinear quadruple-tank model and its linearisation (eqs. 48-57)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from plant_emulators.models import ModelError, PlantModel
from plant_emulators.models.quadtank import (
    QUADTANK_PARAMETER_SETS,
    QuadTankModel,
    QuadTankParams,
    derivatives,
    equilibrium,
    is_minimum_phase,
    linearize,
    load_params,
    time_constants,
    transfer_function_matrix,
    transmission_zeros,
)

SET_NAMES = ("paper", "johansson-minus", "johansson-plus")
PAPER = QUADTANK_PARAMETER_SETS["paper"]
P_MINUS = QUADTANK_PARAMETER_SETS["johansson-minus"]
P_PLUS = QUADTANK_PARAMETER_SETS["johansson-plus"]


def run(model: QuadTankModel, u, duration: float, dt: float) -> np.ndarray:
    """Hold ``u`` for ``duration`` s in steps of ``dt``; return the levels after each step."""
    n = round(duration / dt)
    out = np.empty((n, 4))
    for i in range(n):
        model.step(u, dt)
        out[i] = model.levels
    return out


# --------------------------------------------------------------- parameter sets
def test_parameter_sets_and_keys():
    assert set(QUADTANK_PARAMETER_SETS) == set(SET_NAMES)
    assert PAPER.A == (4.9, 4.9, 4.9, 4.9)
    assert PAPER.a == (0.03, 0.03, 0.03, 0.03)
    assert PAPER.k == (1.6, 1.6)
    assert PAPER.kc == 0.5
    assert PAPER.g == 981.0
    assert PAPER.gamma == (0.7, 0.6)
    assert PAPER.v_nominal == (2.5, 2.5)
    assert P_MINUS.k == (3.33, 3.35) and P_MINUS.gamma == (0.7, 0.6)
    assert P_PLUS.k == (3.14, 3.29) and P_PLUS.gamma == (0.43, 0.34)
    for name in SET_NAMES:
        assert load_params(name) is QUADTANK_PARAMETER_SETS[name]


@pytest.mark.parametrize("name", SET_NAMES)
def test_operating_point_fits_in_the_tanks(name):
    p = QUADTANK_PARAMETER_SETS[name]
    h = equilibrium(p, p.v_nominal)
    assert np.all(h > 0.5) and np.all(h < p.h_max)


def test_paper_operating_point_is_mid_range_and_survives_the_valve_change():
    h = equilibrium(PAPER, PAPER.v_nominal)
    np.testing.assert_allclose(h, [10.96387, 7.33945, 1.44977, 0.81549], atol=1e-5)
    assert 0.3 * PAPER.h_max < h[1] < h[0] < 0.6 * PAPER.h_max
    # The paper moves g1 from 0.7 to 0.6 online: still inside the tanks.
    h_after = equilibrium(PAPER.with_gamma(g1=0.6), PAPER.v_nominal)
    np.testing.assert_allclose(h_after, [9.06105, 9.06105, 1.44977, 1.44977], atol=1e-5)
    # Johansson's 3 V would put h1 at 79 % of the tank height.
    assert equilibrium(PAPER, [3.0, 3.0])[0] == pytest.approx(15.788, abs=1e-3)


def test_equilibrium_closed_form_is_a_root_of_the_rhs():
    for p in QUADTANK_PARAMETER_SETS.values():
        for v in ([0.5, 4.0], [3.0, 3.0], [1.0, 0.0]):
            h = equilibrium(p, v)
            np.testing.assert_allclose(derivatives(p, h, v), 0.0, atol=1e-13)


# Johansson (2000), Table II. His levels are measured on the rig and do not quite match
# the equilibrium of his own (identified) constants: the largest gaps are 0.17 cm (h3 of
# P-, h2 of P+), so they are checked at 0.2 cm, not 0.15 cm.
PUBLISHED_H0 = {
    "johansson-minus": (12.4, 12.7, 1.8, 1.4),
    "johansson-plus": (12.6, 13.0, 4.8, 4.9),
}
COMPUTED_H0 = {
    "johansson-minus": (12.2630, 12.7832, 1.6339, 1.4090),
    "johansson-plus": (12.4419, 13.1668, 4.7303, 4.9863),
}


@pytest.mark.parametrize("name", sorted(PUBLISHED_H0))
def test_johansson_equilibria_match_published_levels(name):
    p = QUADTANK_PARAMETER_SETS[name]
    h = equilibrium(p, p.v_nominal)
    np.testing.assert_allclose(h, COMPUTED_H0[name], atol=1e-4)
    gap = np.abs(h - PUBLISHED_H0[name])
    assert gap.max() < 0.17
    assert gap.max() > 0.15  # the brief's 0.15 cm would fail: keep the record honest


@pytest.mark.parametrize("name", SET_NAMES)
def test_integrated_steady_state_equals_analytic_equilibrium(name):
    p = QUADTANK_PARAMETER_SETS[name]
    model = QuadTankModel(p, h0=np.zeros(4))  # from empty tanks
    run(model, p.v_nominal, duration=4000.0, dt=5.0)
    np.testing.assert_allclose(model.levels, equilibrium(p, p.v_nominal), rtol=0, atol=1e-6)
    np.testing.assert_allclose(model.outputs(), p.kc * model.levels[:2], atol=1e-15)
    # Started at the equilibrium, the scheme stays there (fixed point of RK4).
    model = QuadTankModel(p)
    run(model, p.v_nominal, duration=100.0, dt=1.0)
    np.testing.assert_allclose(model.levels, equilibrium(p, p.v_nominal), rtol=1e-13)


# -------------------------------------------------------------- integration
def test_rk4_matches_a_tight_reference_and_has_fourth_order():
    p = PAPER
    h0 = np.array([5.0, 15.0, 3.0, 6.0])
    u = np.array([3.0, 1.5])  # tank 4 drains, tank 3 fills: levels stay positive
    t_end = 100.0
    ref = solve_ivp(
        lambda _t, h: derivatives(p, h, u),
        (0.0, t_end),
        h0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
    ).y[:, -1]
    errors = []
    for sub in (0.8, 0.4, 0.1):
        model = QuadTankModel(p, h0=h0, max_substep=sub)
        run(model, u, duration=t_end, dt=0.8)
        assert np.all(model.levels > 0.3)
        errors.append(np.abs(model.levels - ref).max())
    assert errors[2] < 1e-7  # default sub-step: far below sensor resolution
    assert 10.0 < errors[0] / errors[1] < 22.0  # halving the step: about 2^4


def test_dt_is_split_into_ceil_dt_over_max_substep_equal_substeps():
    u = [2.7, 2.2]
    a = QuadTankModel(PAPER, h0=[4.0, 4.0, 4.0, 4.0], max_substep=0.1)
    a.step(u, 0.35)  # ceil(3.5) = 4 sub-steps of 0.0875 s
    b = QuadTankModel(PAPER, h0=[4.0, 4.0, 4.0, 4.0], max_substep=0.35 / 4)
    for _ in range(4):
        b.step(u, 0.35 / 4)
    np.testing.assert_array_equal(a.levels, b.levels)
    assert a.time == pytest.approx(0.35)


# ------------------------------------------------------------- linearisation
@pytest.mark.parametrize("name", SET_NAMES)
def test_linearize_matches_finite_differences_of_the_rhs(name):
    p = QUADTANK_PARAMETER_SETS[name]
    v0 = np.array(p.v_nominal)
    h0 = equilibrium(p, v0)
    A, B, C = linearize(p, h0, v0)
    A_fd = np.zeros((4, 4))
    for j in range(4):
        d = np.zeros(4)
        d[j] = 1e-5 * h0[j]
        A_fd[:, j] = (derivatives(p, h0 + d, v0) - derivatives(p, h0 - d, v0)) / (2 * d[j])
    B_fd = np.zeros((4, 2))
    for j in range(2):
        d = np.zeros(2)
        d[j] = 1e-4
        B_fd[:, j] = (derivatives(p, h0, v0 + d) - derivatives(p, h0, v0 - d)) / (2 * d[j])
    np.testing.assert_allclose(A, A_fd, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(B, B_fd, rtol=1e-5, atol=1e-12)
    np.testing.assert_array_equal(C, [[p.kc, 0, 0, 0], [0, p.kc, 0, 0]])
    # eq. (49) written with the time constants of eq. (56)
    T = time_constants(p, h0)
    np.testing.assert_allclose(np.diag(A), -1.0 / T, rtol=1e-14)
    assert A[0, 2] == pytest.approx(p.A[2] / (p.A[0] * T[2]), rel=1e-14)
    assert A[1, 3] == pytest.approx(p.A[3] / (p.A[1] * T[3]), rel=1e-14)
    # h0 = None means the equilibrium at v_nominal
    for M, M0 in zip(linearize(p, None), (A, B, C), strict=True):
        np.testing.assert_array_equal(M, M0)


@pytest.mark.parametrize("name", SET_NAMES)
def test_transfer_function_equals_state_space(name):
    p = QUADTANK_PARAMETER_SETS[name]
    h0 = equilibrium(p, p.v_nominal)
    A, B, C = linearize(p, h0)
    for s in (0.0, 0.01j, 0.05 + 0.1j, 1j, -0.005, 2.0 - 3.0j):
        G_ss = C @ np.linalg.solve(s * np.eye(4) - A, B)
        G = transfer_function_matrix(p, h0, s)
        assert G.shape == (2, 2) and G.dtype == complex
        np.testing.assert_allclose(G, G_ss, rtol=0, atol=1e-10)


def test_paper_eq57_as_printed_differs_only_when_pump_gains_differ():
    # The printed off-diagonals use c1 (with k1) in G12 and c2 (with k2) in G21.
    for p, expect_equal in ((PAPER, True), (P_MINUS, False)):
        h0 = equilibrium(p, p.v_nominal)
        T1 = time_constants(p, h0)[0]
        c1 = T1 * p.k[0] * p.kc / p.A[0]
        G = transfer_function_matrix(p, h0, 0.0)
        printed_g12 = (1 - p.gamma[1]) * c1
        assert bool(abs(G[0, 1] - printed_g12) < 1e-12) is expect_equal


def test_time_constants_of_johansson_table():
    # Johansson (2000): P- (62, 90, 23, 30) s, P+ (63, 91, 39, 56) s from the rounded h0.
    np.testing.assert_allclose(
        time_constants(P_MINUS, PUBLISHED_H0["johansson-minus"]), [62, 90, 23, 30], atol=1.0
    )
    np.testing.assert_allclose(
        time_constants(P_PLUS, PUBLISHED_H0["johansson-plus"]), [63, 91, 39, 56], atol=1.0
    )


# --------------------------------------------------------------------- zeros
@pytest.mark.parametrize(
    ("gamma", "signs"),
    [
        ((0.7, 0.6), (-1, -1)),
        ((0.9, 0.9), (-1, -1)),
        ((1.0, 0.5), (-1, -1)),
        ((0.6, 0.4), (-1, 0)),
        ((0.5, 0.5), (-1, 0)),
        ((0.43, 0.34), (-1, 1)),
        ((0.2, 0.3), (-1, 1)),
    ],
)
@pytest.mark.parametrize("name", SET_NAMES)
def test_zero_signs_follow_table2(name, gamma, signs):
    p = QUADTANK_PARAMETER_SETS[name].with_gamma(*gamma)
    h0 = equilibrium(QUADTANK_PARAMETER_SETS[name], QUADTANK_PARAMETER_SETS[name].v_nominal)
    z = transmission_zeros(p, h0)
    assert z.shape == (2,) and z[0] <= z[1]
    for zi, sign in zip(z, signs, strict=True):
        if sign == 0:
            assert abs(zi) < 1e-12
        else:
            assert np.sign(zi) == sign and abs(zi) > 1e-4
    assert is_minimum_phase(p) is (sum(gamma) > 1)
    # They really are zeros of det G(s) (relative to the DC determinant).
    scale = abs(np.linalg.det(transfer_function_matrix(p, h0, 1e-3j)))
    for zi in z:
        if not np.any(np.isclose(zi, -1.0 / time_constants(p, h0), rtol=1e-9)):
            assert abs(np.linalg.det(transfer_function_matrix(p, h0, zi))) < 1e-9 * scale


def test_zeros_match_johansson():
    # Johansson (2000): P- zeros -0.060, -0.018; P+ zeros -0.057, +0.013 (1/s).
    np.testing.assert_allclose(transmission_zeros(P_MINUS, None), [-0.060, -0.018], atol=1e-3)
    np.testing.assert_allclose(transmission_zeros(P_PLUS, None), [-0.057, 0.013], atol=1e-3)


def test_zeros_undefined_without_direct_flow():
    with pytest.raises(ModelError, match=r"no finite zeros for g1 \* g2 = 0"):
        transmission_zeros(PAPER.with_gamma(g1=0.0), None)


# ------------------------------------------------------------- step response
def crossing_time(t: np.ndarray, x: np.ndarray, level: float) -> float:
    """First time ``x`` reaches ``level`` (rising), linearly interpolated between samples."""
    i = int(np.argmax(x >= level))
    assert i > 0 and x[i] >= level
    return float(t[i - 1] + (level - x[i - 1]) / (x[i] - x[i - 1]) * (t[i] - t[i - 1]))


@pytest.mark.parametrize("name", SET_NAMES)
def test_v1_step_response_time_constants(name):
    p = QUADTANK_PARAMETER_SETS[name]
    v0 = np.array(p.v_nominal)
    h0 = equilibrium(p, v0)
    T = time_constants(p, h0)
    dv = 0.01 * v0[0]  # a 1 % step of pump 1
    v_new = v0 + np.array([dv, 0.0])
    h_inf = equilibrium(p, v_new)  # true (nonlinear) final levels
    model = QuadTankModel(p)
    dt = 0.02
    t = dt * np.arange(0, round(2.5 * T.max() / dt) + 1)
    traj = np.vstack([h0, run(model, v_new, duration=t[-1], dt=dt)])
    rise = traj - h0
    final = h_inf - h0
    assert final[0] > 0 and final[1] > 0 and final[3] > 0 and final[2] == 0.0
    np.testing.assert_array_equal(traj[:, 2], h0[2])  # tank 3 is fed by pump 2 only
    # h1 and h4 are first-order tanks fed directly by pump 1: 63.2 % of the way at T.
    target = 1.0 - math.exp(-1.0)
    for i in (0, 3):
        t63 = crossing_time(t, rise[:, i], target * final[i])
        assert t63 == pytest.approx(T[i], rel=0.05), (i, t63, T[i])
        assert t63 == pytest.approx(T[i], rel=0.02)  # in fact much closer
    # h1's initial slope is g1 k1 dv / A1 exactly, i.e. final_lin / T1.
    slope = (traj[1, 0] - traj[0, 0]) / dt
    assert slope == pytest.approx(p.gamma[0] * p.k[0] * dv / p.A[0], rel=2e-3)
    # h2 rises only through tank 4 (second order): flat start, lagging a first-order tank.
    i_early = round(0.05 * T[1] / dt)
    assert 0 < rise[i_early, 1] < 0.5 * final[1] * (1 - math.exp(-0.05))
    assert np.all(np.diff(traj[:, 1]) >= 0)


# ---------------------------------------------------------- flow ratio change
def test_set_flow_ratios_moves_the_equilibrium_as_predicted():
    model = QuadTankModel(PAPER)
    v = PAPER.v_nominal
    run(model, v, duration=30.0, dt=1.0)
    before = model.levels
    model.set_flow_ratios(g1=0.6)  # the paper's valve change at 30 s
    np.testing.assert_array_equal(model.levels, before)  # levels are continuous
    assert model.params.gamma == (0.6, 0.6)
    assert model.params == PAPER.with_gamma(g1=0.6)
    run(model, v, duration=1500.0, dt=5.0)
    expected = equilibrium(PAPER.with_gamma(g1=0.6), v)
    np.testing.assert_allclose(model.levels, expected, atol=1e-6)
    # less direct flow into tank 1, more into tank 4 (and so into tank 2)
    h_old = equilibrium(PAPER, v)
    assert expected[0] < h_old[0] and expected[3] > h_old[3] and expected[1] > h_old[1]
    model.set_flow_ratios(g2=0.3)
    assert model.params.gamma == (0.6, 0.3)
    with pytest.raises(ModelError, match=r"^gamma\[0\] must be in \[0, 1\], got 1.5$"):
        model.set_flow_ratios(g1=1.5)
    assert model.params.gamma == (0.6, 0.3)
    model.reset()
    assert model.params is PAPER and model.time == 0.0
    np.testing.assert_array_equal(model.levels, h_old)


# ---------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    ("u", "dt", "message"),
    [
        ([math.nan, 1.0], 1.0, "pump voltages must be finite, got [nan, 1.0]"),
        ([1.0, math.inf], 1.0, "pump voltages must be finite, got [1.0, inf]"),
        ([1.0, 2.0, 3.0], 1.0, "pump voltages must have shape (2,), got (3,)"),
        ([[1.0, 2.0]], 1.0, "pump voltages must have shape (2,), got (1, 2)"),
        (1.0, 1.0, "pump voltages must have shape (2,), got ()"),
        (["a", "b"], 1.0, "pump voltages must be numbers, got ['a', 'b']"),
        ([1.0, 1.0], 0.0, "dt must be a finite number > 0 s, got 0.0"),
        ([1.0, 1.0], -1, "dt must be a finite number > 0 s, got -1"),
        ([1.0, 1.0], math.nan, "dt must be a finite number > 0 s, got nan"),
        ([1.0, 1.0], "1", "dt must be a finite number > 0 s, got '1'"),
    ],
)
def test_step_refuses_bad_inputs_and_keeps_state(u, dt, message):
    model = QuadTankModel(PAPER)
    model.step(PAPER.v_nominal, 1.0)
    levels, time, y = model.levels, model.time, model.outputs()
    with pytest.raises(ModelError) as info:
        model.step(u, dt)
    assert str(info.value) == message
    np.testing.assert_array_equal(model.levels, levels)
    assert model.time == time
    np.testing.assert_array_equal(model.outputs(), y)


def test_constructor_refuses_bad_arguments():
    with pytest.raises(
        ModelError, match=r"^h0 must be in \[0, 20\] cm, got \[-1.0, 1.0, 1.0, 1.0\]$"
    ):
        QuadTankModel(PAPER, h0=[-1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ModelError, match=r"^h0 must have shape \(4,\), got \(3,\)$"):
        QuadTankModel(PAPER, h0=[1.0, 1.0, 1.0])
    with pytest.raises(ModelError, match=r"^noise_std must be >= 0 V, got -0.1$"):
        QuadTankModel(PAPER, noise_std=-0.1)
    with pytest.raises(ModelError, match=r"^max_substep must be > 0 s, got 0.0$"):
        QuadTankModel(PAPER, max_substep=0.0)
    with pytest.raises(ModelError, match=r"^params must be a QuadTankParams, got dict$"):
        QuadTankModel({})  # type: ignore[arg-type]


def test_params_validation_messages():
    cases = [
        ({"A": (4.9, -4.9, 4.9, 4.9)}, "A[1] must be > 0 cm^2, got -4.9"),
        ({"a": (0.03, 0.03, 5.0, 0.03)}, "a[2] must be smaller than A[2] = 4.9 cm^2, got 5.0"),
        ({"gamma": (0.7, 1.2)}, "gamma[1] must be in [0, 1], got 1.2"),
        ({"k": (1.6,)}, "k must have 2 values, got 1"),
        ({"kc": math.nan}, "kc must be a finite number, got nan"),
        ({"v_nominal": (11.0, 1.0)}, "v_nominal[0] must be in [0, 10] V, got 11.0"),
        ({"h_max": 0}, "h_max must be > 0 cm, got 0.0"),
        ({"g": True}, "g must be a finite number, got True"),
    ]
    for change, message in cases:
        with pytest.raises(ModelError) as info:
            replace(PAPER, **change)
        assert str(info.value) == message


def test_linearisation_refuses_bad_operating_points():
    with pytest.raises(ModelError, match=r"^the linearisation needs every level > 0 cm"):
        linearize(PAPER, [10.0, 7.0, 0.0, 1.0])
    with pytest.raises(ModelError, match=r"is not the equilibrium for v0 = \[3.0, 3.0\] V"):
        linearize(P_MINUS, PUBLISHED_H0["johansson-minus"], [3.0, 3.0])
    h = [10.0, 10.0, 10.0, 10.0]
    pole = -1.0 / time_constants(PAPER, h)[0]
    with pytest.raises(ModelError, match=r"^s = \(-0\.04\d+\+0j\) is a pole of G\(s\)$"):
        transfer_function_matrix(PAPER, h, pole)


def write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


PAPER_TOML = """\
name = "paper"
A = [4.9, 4.9, 4.9, 4.9]
a = [0.03, 0.03, 0.03, 0.03]
k = [1.6, 1.6]
gamma = [0.7, 0.6]
kc = 0.5
g = 981.0
v_nominal = [2.5, 2.5]
"""


def test_load_params_from_toml(tmp_path):
    assert load_params(write(tmp_path, PAPER_TOML)) == PAPER
    path = write(tmp_path, PAPER_TOML.replace('name = "paper"\n', ""), "bench-rig.toml")
    p = load_params(str(path))
    assert p.name == "bench-rig" and p == replace(PAPER, name="bench-rig")
    assert p.h_max == 20.0 and p.v_max == 10.0 and isinstance(p.A, tuple)


def test_load_params_errors_name_file_and_key(tmp_path):
    bad_area = write(tmp_path, PAPER_TOML.replace("A = [4.9, 4.9,", "A = [4.9, -4.9,"))
    with pytest.raises(ModelError) as info:
        load_params(bad_area)
    assert str(info.value) == f"{bad_area}: A[1] must be > 0 cm^2, got -4.9"

    bad_gamma = write(tmp_path, PAPER_TOML.replace("gamma = [0.7, 0.6]", "gamma = [0.7, 1.6]"))
    with pytest.raises(ModelError) as info:
        load_params(bad_gamma)
    assert str(info.value) == f"{bad_gamma}: gamma[1] must be in [0, 1], got 1.6"

    missing = write(tmp_path, PAPER_TOML.replace("kc = 0.5\n", ""))
    with pytest.raises(ModelError) as info:
        load_params(missing)
    assert str(info.value) == f"{missing}: missing key 'kc'"

    typo = write(tmp_path, PAPER_TOML + "kx = 1.0\n")
    with pytest.raises(ModelError) as info:
        load_params(typo)
    assert str(info.value).startswith(f"{typo}: unknown key 'kx' (allowed: name, A, a, k,")

    wrong_type = write(tmp_path, PAPER_TOML.replace("kc = 0.5", 'kc = "0.5"'))
    with pytest.raises(ModelError) as info:
        load_params(wrong_type)
    assert str(info.value) == f"{wrong_type}: kc must be a finite number, got '0.5'"

    broken = write(tmp_path, "A = [4.9,\n")
    with pytest.raises(ModelError, match=r": invalid TOML: "):
        load_params(broken)

    with pytest.raises(ModelError) as info:
        load_params("paper-x")
    assert str(info.value) == (
        "unknown quadruple-tank parameter set 'paper-x': expected one of 'paper', "
        "'johansson-minus', 'johansson-plus' or the path of a TOML file"
    )


# ------------------------------------------------------------- level limits
def test_levels_never_go_negative_with_pumps_off():
    for sub in (0.1, 2.0):  # also with coarse sub-steps that overshoot below zero
        model = QuadTankModel(PAPER, max_substep=sub)
        traj = run(model, [0.0, 0.0], duration=3000.0, dt=2.0)
        assert traj.min() >= 0.0
        np.testing.assert_array_equal(model.levels, 0.0)  # drained in finite time
        assert not model.overflow.any()
    # Negative commands are clamped to 0 V, not pumped backwards.
    model = QuadTankModel(PAPER)
    model.step([-5.0, -1.0], 10.0)
    assert model.saturated.tolist() == [True, True]
    assert np.all(model.levels < equilibrium(PAPER, PAPER.v_nominal))


def test_overflow_at_full_pump_voltage():
    p = PAPER
    h_full = equilibrium(p, [p.v_max, p.v_max])
    assert h_full.tolist() > [0, 0, 0, 0]
    assert (h_full > p.h_max).tolist() == [True, True, True, False]  # tanks 1, 2, 3 spill
    model = QuadTankModel(p)
    assert not model.overflow.any()
    model.step([12.0, 10.0], 0.5)
    assert model.saturated.tolist() == [True, False]
    run(model, [p.v_max, p.v_max], duration=600.0, dt=2.0)
    assert model.overflow.tolist() == [True, True, True, False]
    np.testing.assert_array_equal(model.levels[:3], p.h_max)
    assert model.levels[3] == pytest.approx(h_full[3], abs=1e-6)
    np.testing.assert_allclose(model.outputs(), [p.kc * p.h_max] * 2)
    # back to nominal: the flags clear once the levels leave the rim
    run(model, p.v_nominal, duration=50.0, dt=1.0)
    assert not model.overflow.any()
    assert np.all(model.levels < p.h_max)


@settings(max_examples=40, deadline=None)
@given(
    u=st.lists(st.floats(-5.0, 15.0), min_size=2, max_size=2),
    dt=st.floats(0.01, 30.0),
    h0=st.lists(st.floats(0.0, 20.0), min_size=4, max_size=4),
)
def test_levels_stay_within_the_tanks(u, dt, h0):
    model = QuadTankModel(P_PLUS, h0=h0)
    for _ in range(3):
        y = model.step(u, dt)
        h = model.levels
        assert np.all(h >= 0.0) and np.all(h <= P_PLUS.h_max)
        np.testing.assert_array_equal(y, P_PLUS.kc * h[:2])
        np.testing.assert_array_equal(model.saturated, (np.array(u) < 0) | (np.array(u) > 10))


# ------------------------------------------------------------------- noise
def test_sensor_noise_std_and_reproducibility():
    def measure(seed):
        model = QuadTankModel(PAPER, noise_std=0.01, seed=seed)
        y0 = model.outputs()
        np.testing.assert_array_equal(y0, PAPER.kc * model.levels[:2])  # noise-free at t=0
        ys = np.empty((4000, 2))
        clean = np.empty((4000, 2))
        for i in range(4000):
            ys[i] = model.step(PAPER.v_nominal, 0.1)
            clean[i] = PAPER.kc * model.levels[:2]
            if i == 0:
                np.testing.assert_array_equal(model.outputs(), ys[0])  # last measurement
        return ys, clean, model

    ys, clean, model = measure(7)
    std = (ys - clean).std(axis=0)
    np.testing.assert_allclose(std, 0.01, rtol=0.1)
    assert abs((ys - clean).mean()) < 0.01 * 5 / math.sqrt(4000)
    ys2, _, _ = measure(7)
    np.testing.assert_array_equal(ys, ys2)
    ys3, _, _ = measure(8)
    assert not np.array_equal(ys, ys3)
    model.reset()  # re-seeds: the same sequence again
    again = np.array([model.step(PAPER.v_nominal, 0.1) for _ in range(10)])
    np.testing.assert_array_equal(again, ys[:10])


def test_is_a_plant_model():
    model = QuadTankModel(P_MINUS)
    assert isinstance(model, PlantModel)
    assert model.input_names == ("v1", "v2")
    assert model.output_names == ("y1", "y2")
    assert model.sample_time is None
    levels = model.levels
    levels[0] = -1.0  # a copy
    assert model.levels[0] > 0
    y = model.step([3.0, 3.0], 0.5)
    assert y.shape == (2,) and model.time == 0.5
    assert isinstance(QUADTANK_PARAMETER_SETS["paper"], QuadTankParams)
