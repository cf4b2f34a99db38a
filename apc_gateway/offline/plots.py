"""PNG plots of offline runs: outputs with setpoints, inputs with limits, prediction error.

One figure per scenario, one column per output (output ``i`` is paired with input ``i``:
the drone's ``u_x`` drives ``x``, the tank's pump ``v1`` mainly ``y1``), three rows:

1. every controller's output, the setpoint dashed in black, plant changes (valve moves,
   sensor faults) marked by purple dash-dotted lines;
2. every controller's input, the absolute limits dotted in grey;
3. the one-step prediction error of the controllers that have a model (all-zero traces,
   i.e. controllers without one, are left out), a red vertical line at every covariance
   reset.

Each controller keeps its colour in every row. matplotlib is an optional dependency (the
``plot`` extra, installed with ``dev``); without it :func:`plot_runs` returns ``False``
and writes nothing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .closed_loop import ClosedLoopResult

__all__ = ["build_figure", "plot_runs"]

EVENT_COLOR = "tab:purple"
RESET_COLOR = "tab:red"
LIMIT_COLOR = "0.5"


def build_figure(
    title: str,
    runs: Mapping[str, ClosedLoopResult],
    events: Sequence[tuple[float, str]] = (),
) -> Any:
    """The matplotlib figure of ``runs`` (``label -> result``, same schedule).

    Parameters
    ----------
    title : str
        Figure title.
    runs : Mapping[str, ClosedLoopResult]
        Runs to overlay; all have the same outputs, inputs and setpoint schedule.
    events : sequence of (float, str)
        Plant changes to mark on the output row: ``(time in s, label)``.

    Returns
    -------
    matplotlib.figure.Figure
        Axes ``fig.axes`` in row-major order, 3 rows by ``max(r, s)`` columns.

    Raises
    ------
    ValueError
        If ``runs`` is empty.
    ImportError
        If matplotlib is not installed.
    """
    if not runs:
        raise ValueError("nothing to plot: no runs")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(runs.values()))
    r, n_in = len(first.output_names), len(first.input_names)
    cols = max(r, n_in)
    cycle = matplotlib.rcParams["axes.prop_cycle"].by_key().get("color", ["C0"])
    color = {label: cycle[i % len(cycle)] for i, label in enumerate(runs)}
    fig, axes = plt.subplots(3, cols, sharex=True, figsize=(4.2 * cols, 8.5), squeeze=False)
    for i, name in enumerate(first.output_names):
        ax = axes[0, i]
        for label, res in runs.items():
            ax.plot(res.t, res.y[:, i], linewidth=1.0, label=label, color=color[label])
        ax.plot(first.t, first.ysp[:, i], "k--", linewidth=0.8, label="setpoint")
        for t, text in events:
            ax.axvline(t, color=EVENT_COLOR, linestyle="-.", linewidth=0.8)
            ax.annotate(text, (t, 1.0), xycoords=("data", "axes fraction"), fontsize=7, va="top")
        ax.set_title(name, fontsize=10)
    limited = next((res for res in runs.values() if res.u_min is not None), None)
    for j, name in enumerate(first.input_names):
        ax = axes[1, j]
        for label, res in runs.items():
            ax.plot(res.t, res.u[:, j], linewidth=1.0, label=label, color=color[label])
        if limited is not None and limited.u_min is not None and limited.u_max is not None:
            for v in (limited.u_min[j], limited.u_max[j]):
                if np.isfinite(v):
                    ax.axhline(v, color=LIMIT_COLOR, linestyle=":", linewidth=0.8)
        ax.set_title(name, fontsize=10)
    with_model = {k: res for k, res in runs.items() if np.any(res.prediction_error != 0.0)}
    for i in range(r):
        ax = axes[2, i]
        for label, res in with_model.items():
            ax.plot(
                res.t, res.prediction_error[:, i], linewidth=0.8, label=label, color=color[label]
            )
            for t in res.reset_times:
                ax.axvline(t, color=RESET_COLOR, linewidth=0.8, alpha=0.7)
        if not with_model:
            ax.text(0.5, 0.5, "no controller with a model", ha="center", transform=ax.transAxes)
        ax.set_xlabel("plant time (s)")
    axes[0, 0].set_ylabel("output (dashed: setpoint)")
    axes[1, 0].set_ylabel("input (dotted: limits)")
    axes[2, 0].set_ylabel("one-step prediction error\n(red: covariance reset)")
    for ax in (*axes[0, r:], *axes[2, r:], *axes[1, n_in:]):
        ax.set_visible(False)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_runs(
    path: Path,
    title: str,
    runs: Mapping[str, ClosedLoopResult],
    events: Sequence[tuple[float, str]] = (),
) -> bool:
    """Write :func:`build_figure` of ``runs`` to the PNG file ``path``.

    Parameters
    ----------
    path : Path
        PNG file to write (its directory must exist).
    title, runs, events
        As for :func:`build_figure`.

    Returns
    -------
    bool
        ``False`` if matplotlib is not installed (nothing written).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig = build_figure(title, runs, events)
    try:
        fig.savefig(path, dpi=90)
    finally:
        plt.close(fig)
    return True
