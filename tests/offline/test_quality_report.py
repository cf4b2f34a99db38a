"""Plots and Markdown reports of the offline runs (``--report DIR``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from apc_gateway.cli import main
from apc_gateway.control import AdaptationSettings, MimoApc
from apc_gateway.offline import drone_scenario, run_closed_loop
from apc_gateway.offline.comparison_drone import wrong_prior
from apc_gateway.offline.comparison_tank import run_scenario, short_scenarios
from apc_gateway.offline.plots import plot_runs
from apc_gateway.offline.quality import run_quality, scenario_events
from apc_gateway.offline.report import write_quality_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tank_runs() -> dict:
    sc = short_scenarios()[0]  # minimum phase, paper tank
    return {c: run_scenario(sc, c) for c in ("mimo-apc-adaptive", "pi")}


def test_tank_runs_carry_prediction_error_limits_and_reset_times(tank_runs) -> None:
    apc = tank_runs["mimo-apc-adaptive"].to_closed_loop()
    pi = tank_runs["pi"].to_closed_loop()
    N = apc.t.shape[0]
    assert apc.prediction_error.shape == (N, 2) and pi.prediction_error.shape == (N, 2)
    # the APC's a-priori error is what its estimator saw: non-zero around the steps, small
    assert 1e-3 < np.abs(apc.prediction_error).max() < 0.1
    assert not np.any(pi.prediction_error)  # the PI has no model
    assert apc.reset_times == () and apc.resets == 0  # threshold 0.15 V is never reached
    np.testing.assert_array_equal(apc.u_min, [0.0, 0.0])
    np.testing.assert_array_equal(apc.u_max, [10.0, 10.0])
    assert apc.u.min() >= 0.0 and apc.u.max() <= 10.0


def test_closed_loop_records_when_each_covariance_reset_happened() -> None:
    settings = AdaptationSettings(forgetting=0.995, p0=1.0, reset_threshold=0.01, reset_holdoff=30)
    base, plant, sp = drone_scenario()
    ctrl = MimoApc(  # the 30 %-wrong prior: its prediction errors trip the 0.01 threshold
        wrong_prior(),
        horizon=base.horizon,
        sample_time=base.sample_time,
        driver=base.driver,
        limits=base.limits,
        adaptation=settings,
    )
    res = run_closed_loop(ctrl, plant, sp)
    assert res.resets == len(res.reset_times) > 1
    k = np.round(np.asarray(res.reset_times) / res.sample_time)
    np.testing.assert_allclose(k * res.sample_time, res.reset_times, atol=1e-9)
    assert np.all(np.diff(k) > 30)  # the hold-off keeps resets more than 30 samples apart
    np.testing.assert_array_equal(res.u_min, -np.ones(4))


def test_plot_runs_writes_a_png_with_every_run(tmp_path, tank_runs) -> None:
    runs = {c: r.to_closed_loop() for c, r in tank_runs.items()}
    path = tmp_path / "tank.png"
    assert plot_runs(path, "tank", runs, [(171.0, "g1 0.6")])
    assert path.read_bytes().startswith(PNG_MAGIC)
    with pytest.raises(ValueError, match="nothing to plot"):
        plot_runs(tmp_path / "empty.png", "empty", {})
    assert not (tmp_path / "empty.png").exists()


def _vlines(ax, color: str) -> list[float]:
    from matplotlib.colors import to_rgba

    return [
        float(line.get_xdata()[0])
        for line in ax.get_lines()
        if to_rgba(line.get_color()) == to_rgba(color) and len(set(line.get_xdata())) == 1
    ]


def test_figure_shows_limits_events_resets_and_keeps_colours(tank_runs) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    from apc_gateway.offline import plots

    apc = tank_runs["mimo-apc-adaptive"].to_closed_loop()
    apc = dataclasses.replace(apc, reset_times=(50.0, 120.0))
    pi = dataclasses.replace(tank_runs["pi"].to_closed_loop(), u_min=None, u_max=None)
    fig = plots.build_figure("t", {"pi": pi, "apc": apc}, [(171.0, "g1 0.6")])
    try:
        axes = np.array(fig.axes).reshape(3, 2)
        for ax in axes[0]:  # the valve change on every output
            assert _vlines(ax, plots.EVENT_COLOR) == [171.0]
        for ax in axes[1]:  # limits from the first run that has them (the APC's)
            levels = sorted(
                float(line.get_ydata()[0])
                for line in ax.get_lines()
                if to_rgba(line.get_color()) == to_rgba(plots.LIMIT_COLOR)
            )
            assert levels == [0.0, 10.0]
        for ax in axes[2]:  # only the APC has a model; its resets are marked
            assert len([ln for ln in ax.get_lines() if len(set(ln.get_xdata())) > 1]) == 1
            assert _vlines(ax, plots.RESET_COLOR) == [50.0, 120.0]
        # the APC keeps its colour from the output row to the error row
        out_colour = axes[0, 0].get_lines()[1].get_color()
        err_colour = next(ln for ln in axes[2, 0].get_lines() if len(set(ln.get_xdata())) > 1)
        assert to_rgba(out_colour) == to_rgba(err_colour.get_color())
    finally:
        plt.close(fig)


def test_quality_report_has_the_tables_and_one_plot_per_scenario(tmp_path) -> None:
    traces: dict = {}
    result = run_quality(["min-phase-paper"], robustness_draws=0, traces=traces)
    assert set(traces) == {"min-phase-paper"}
    assert set(traces["min-phase-paper"]) == {
        "mimo-apc-adaptive",
        "mimo-apc-paper-law",
        "pi",
        "siso-apc",
        "mpc-oracle",
    }
    from apc_gateway.offline.quality import render_results_md

    md_path = write_quality_report(
        tmp_path / "rep", render_results_md(result), traces, scenario_events()
    )
    md = md_path.read_text()
    assert "### Scenario `min-phase-paper`" in md
    assert "| mimo-apc-adaptive | y1 |" in md and "| siso-apc | y2 |" in md
    assert "![min-phase-paper](min-phase-paper.png)" in md
    assert (tmp_path / "rep" / "min-phase-paper.png").read_bytes().startswith(PNG_MAGIC)


def test_scenario_events_name_the_valve_changes() -> None:
    ev = scenario_events()
    assert ev["min-phase-paper-30s"] == [(30.0, "g1 0.6")]
    assert [label for _, label in ev["nmp-paper"]] == ["g1 0.4"]


def test_bench_quality_refuses_an_unknown_scenario(capsys) -> None:
    assert main(["bench", "quality", "--scenario", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        "apc-gateway bench quality: unknown scenario 'nope'; bench quality takes: "
    )
    assert "drone-waypoints" in err and "nmp-johansson-plus" in err


def test_bench_quality_refuses_a_negative_draw_count(capsys) -> None:
    assert main(["bench", "quality", "--draws", "-1"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "apc-gateway bench quality: argument --draws: must be >= 0, got -1"


def test_bench_quality_report_from_the_command_line(tmp_path, capsys) -> None:
    rep = tmp_path / "report"
    argv = ["bench", "quality", "--scenario", "min-phase-paper", "--json", "--report", str(rep)]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["robustness"] == []
    assert {r["scenario"] for r in out["rows"]} == {"min-phase-paper"}
    assert {r["controller"] for r in out["rows"]} == {
        "mimo-apc-adaptive",
        "mimo-apc-paper-law",
        "pi",
        "siso-apc",
        "mpc-oracle",
    }
    assert (rep / "results.md").is_file() and (rep / "min-phase-paper.png").is_file()


def test_bench_quality_report_to_an_unwritable_place(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    argv = ["bench", "quality", "--scenario", "min-phase-paper", "--report", str(blocker / "d")]
    assert main(argv) == 2
    assert "apc-gateway bench quality: cannot write the report: " in capsys.readouterr().err


def test_non_minimum_phase_section_reports_horizon_and_stability() -> None:
    from apc_gateway.offline.quality import render_results_md

    details: dict = {}
    result = run_quality(["nmp-paper"], robustness_draws=0, details=details)
    hz = details["nmp-paper"]["horizon"]
    assert hz["automatic"] and hz["radius_np4"] > 1.0 and hz["radius"] < 0.98
    final = {d["controller"]: d["final_error_V"] for d in details["nmp-paper"]["oscillation"]}
    assert final["mimo-apc-adaptive"] < 0.05  # measured 8.8e-4 V: back on its setpoints
    assert final["siso-apc"] > 1.0  # the decentralised APC loses the levels
    md = render_results_md(result, details)
    assert f"the automatic choice is Np = {hz['horizon']}" in md
    assert "(target: stable tracking of both levels: met)" in md
    # the SISO pair and the PI lose the levels: said so, not scored as an ISE gain
    assert "- Coupling: the decentralised SISO-APC pair is unstable here" in md
    assert "- The PI (Johansson's, tuned for the minimum-phase P- set and rescaled) is" in md
    assert "| siso-apc | y2 | no: unstable (end error" in md


def test_tuned_driver_section_without_the_baselines_says_so() -> None:
    from apc_gateway.offline.comparison_drone import SCENARIO_TUNED, Row
    from apc_gateway.offline.quality import render_results_md

    row = Row(SCENARIO_TUNED, "mimo-apc", "x", 2.9, 2.5, 51.6, 2.4, 1e-5)
    md = render_results_md({"rows": [row.as_dict()], "robustness": []})
    assert "The baselines were not run (run `drone-waypoints` too for the comparison)." in md
