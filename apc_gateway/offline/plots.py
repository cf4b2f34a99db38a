"""PNG plots of offline runs: outputs with setpoints, inputs with limits, prediction error.

One figure per scenario, one column per output (output ``i`` is paired with input ``i``:
the drone's ``u_x`` drives ``x``, the tank's pump ``v1`` mainly ``y1``), three rows:

1. every controller's output, the setpoint dashed in black;
2. every controller's input, the absolute limits dotted in grey;
   plant changes (valve moves) marked by purple dash-dotted lines;
3. the one-step prediction error of the adaptive controllers (those that report one), a
   red vertical line at every covariance reset.

matplotlib is an optional dependency (the ``plot`` extra, installed with ``dev``); without
it :func:`plot_runs` returns ``False`` and writes nothing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .closed_loop import ClosedLoopResult

__all__ = ["plot_runs"]


def plot_runs(
    path: Path,
    title: str,
    runs: Mapping[str, ClosedLoopResult],
    events: Sequence[tuple[float, str]] = (),
) -> bool:
    """Write the figure of ``runs`` (``label -> result``, same schedule) to ``path``.

    Parameters
    ----------
    path : Path
        PNG file to write (its directory must exist).
    title : str
        Figure title.
    runs : Mapping[str, ClosedLoopResult]
        Runs to overlay; all have the same outputs, inputs and setpoint schedule.
    events : sequence of (float, str)
        Plant changes to mark on the output row: ``(time in s, label)``, e.g. a valve move.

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
    if not runs:
        raise ValueError("nothing to plot: no runs")
    first = next(iter(runs.values()))
    cols = max(len(first.output_names), len(first.input_names))
    fig, axes = plt.subplots(3, cols, sharex=True, figsize=(4.2 * cols, 8.5), squeeze=False)
    for i, name in enumerate(first.output_names):
        ax = axes[0, i]
        for label, res in runs.items():
            ax.plot(res.t, res.y[:, i], linewidth=1.0, label=label)
        ax.plot(first.t, first.ysp[:, i], "k--", linewidth=0.8, label="setpoint")
        for t, text in events:
            ax.axvline(t, color="tab:purple", linestyle="-.", linewidth=0.8)
            ax.annotate(text, (t, 1.0), xycoords=("data", "axes fraction"), fontsize=7, va="top")
        ax.set_title(name, fontsize=10)
    for j, name in enumerate(first.input_names):
        ax = axes[1, j]
        for label, res in runs.items():
            ax.plot(res.t, res.u[:, j], linewidth=1.0, label=label)
        for res in runs.values():
            if res.u_min is not None and res.u_max is not None:
                for v in (res.u_min[j], res.u_max[j]):
                    if np.isfinite(v):
                        ax.axhline(v, color="0.5", linestyle=":", linewidth=0.8)
                break
        ax.set_title(name, fontsize=10)
    adaptive = {k: r for k, r in runs.items() if np.any(r.prediction_error != 0.0)}
    for i in range(len(first.output_names)):
        ax = axes[2, i]
        for label, res in adaptive.items():
            ax.plot(res.t, res.prediction_error[:, i], linewidth=0.8, label=label)
            for t in res.reset_times:
                ax.axvline(t, color="tab:red", linewidth=0.8, alpha=0.7)
        if not adaptive:
            ax.text(0.5, 0.5, "no adaptive controller", ha="center", transform=ax.transAxes)
    axes[0, 0].set_ylabel("output (dashed: setpoint)")
    axes[1, 0].set_ylabel("input (dotted: limits)")
    axes[2, 0].set_ylabel("prediction error\n(red: covariance reset)")
    for ax in axes[2]:
        ax.set_xlabel("plant time (s)")
    r, n_in = len(first.output_names), len(first.input_names)
    for ax in (*axes[0, r:], *axes[2, r:], *axes[1, n_in:]):
        ax.set_visible(False)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True
