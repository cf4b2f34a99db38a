"""Markdown report and PNG plot of an offline run (``apc-gateway simulate --report DIR``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .closed_loop import ClosedLoopResult

__all__ = ["write_report"]


def _plot(path: Path, result: ClosedLoopResult, title: str) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 8))
    for i, name in enumerate(result.output_names):
        (line,) = axes[0].plot(result.t, result.y[:, i], label=name)
        axes[0].plot(result.t, result.ysp[:, i], linestyle="--", color=line.get_color())
    for j, name in enumerate(result.input_names):
        axes[1].plot(result.t, result.u[:, j], label=name)
    axes[2].plot(result.t, np.abs(result.prediction_error).max(axis=1), color="tab:red")
    axes[0].set_ylabel("outputs (dashed: setpoints)")
    axes[1].set_ylabel("inputs")
    axes[2].set_ylabel("max |prediction error|")
    axes[2].set_xlabel("plant time (s)")
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def write_report(directory: Path, summary: Mapping[str, Any], result: ClosedLoopResult) -> Path:
    """Write ``<scenario>.md`` (and ``<scenario>.png`` with matplotlib); return the .md path."""
    directory.mkdir(parents=True, exist_ok=True)
    name = str(summary["scenario"])
    png = directory / f"{name}.png"
    has_plot = _plot(png, result, f"{summary['config']} - {name}")
    lines = [
        f"# {name}: {summary['config']} on the {summary['plant']}",
        "",
        f"{len(result.t)} cycles of {result.sample_time:g} s; final mode "
        f"{summary['final_mode']}; covariance resets {summary['covariance_resets']}. ISE, IAE "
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
