"""Markdown reports with PNG plots of offline runs.

:func:`write_report` is ``apc-gateway simulate CONFIG --scenario NAME --report DIR``: one
loop file through one scenario. :func:`write_quality_report` is ``apc-gateway bench
quality --report DIR``: every scenario of the quality benchmark, every controller, the
tables of ``docs/results.md`` with one plot per scenario.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .closed_loop import ClosedLoopResult
from .plots import plot_runs

__all__ = ["write_quality_report", "write_report"]


def write_report(
    directory: Path,
    summary: Mapping[str, Any],
    result: ClosedLoopResult,
    events: Sequence[tuple[float, str]] = (),
) -> Path:
    """Write ``<scenario>.md`` (and ``<scenario>.png`` with matplotlib); return the .md path.

    ``events`` are plant changes ``(t in s, label)`` to mark on the plot.
    """
    directory.mkdir(parents=True, exist_ok=True)
    name = str(summary["scenario"])
    png = directory / f"{name}.png"
    has_plot = plot_runs(
        png, f"{summary['config']} - {name}", {str(summary["config"]): result}, events
    )
    lines = [
        f"# {name}: {summary['config']} on the {summary['plant']}",
        "",
        f"{len(result.t)} cycles of {result.sample_time:g} s; final mode "
        f"{summary['final_mode']}; covariance resets {summary['covariance_resets']}"
        + (
            " (at t = " + ", ".join(f"{t:g}" for t in result.reset_times) + " s)"
            if result.reset_times
            else ""
        )
        + ". ISE, IAE "
        "and ITAE are T*sum over the whole run; overshoot is the largest over the setpoint "
        "steps, in % of each step.",
        "",
        "| output | ISE | IAE | ITAE | overshoot % | final abs error |",
        "|---|---|---|---|---|---|",
    ]
    for row in summary["outputs"]:
        lines.append(
            f"| {row['name']} | {row['ise']:.4f} | {row['iae']:.4f} | {row['itae']:.2f} | "
            f"{row['overshoot_pct']:.2f} | {row['final_error']:.2e} |"
        )
    if has_plot:
        lines += ["", f"![{name}]({png.name})"]
    path = directory / f"{name}.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_quality_report(
    directory: Path,
    markdown: str,
    traces: Mapping[str, Mapping[str, ClosedLoopResult]],
    events: Mapping[str, Sequence[tuple[float, str]]] | None = None,
) -> Path:
    """Write ``results.md`` (``markdown`` plus the plots) and ``<scenario>.png`` files.

    Parameters
    ----------
    directory : Path
        Created if missing.
    markdown : str
        The rendered tables (:func:`~apc_gateway.offline.quality.render_results_md`).
    traces : Mapping[str, Mapping[str, ClosedLoopResult]]
        ``scenario -> controller -> run``, one plot per scenario.
    events : Mapping[str, sequence of (float, str)], optional
        ``scenario -> plant changes`` to mark on its plot.

    Returns
    -------
    Path
        The ``results.md`` written.
    """
    directory.mkdir(parents=True, exist_ok=True)
    lines = [markdown.rstrip(), "", "## Plots", ""]
    plotted = False
    for scenario, runs in traces.items():
        if not runs:
            continue
        png = directory / f"{scenario}.png"
        marks = (events or {}).get(scenario, ())
        if plot_runs(png, f"{scenario}: " + ", ".join(runs), runs, marks):
            plotted = True
            lines += [
                f"### `{scenario}`",
                "",
                "Outputs with setpoints, inputs with limits, the adaptive controllers' "
                "one-step prediction error with covariance resets (red lines).",
                "",
                f"![{scenario}]({png.name})",
                "",
            ]
    if not plotted:
        lines += ["No plots: matplotlib is not installed (`pip install apc-gateway[plot]`).", ""]
    path = directory / "results.md"
    path.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    return path
