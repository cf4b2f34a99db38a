"""``apc-gateway identify DATA --loop LOOP.toml``: the report, the plot, the prior.

Exit codes: 0 the model passed its checks (and was written with ``--write``); 1 it was
fitted but fails the checks of ``apc-gateway check`` (nothing is written); 2 the data or
the loop file cannot be used (one line saying why).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["identify_command", "model_toml", "report_lines"]

_PROG = "apc-gateway identify"


def _fail(text: str) -> int:
    print(f"{_PROG}: {text}", file=sys.stderr)
    return 2


def report_lines(res: Any, data: Any, outputs: list[str], inputs: list[str]) -> list[str]:
    """The human report of an identification (one line per figure)."""
    T = data.period_s
    val = res.validation
    lines = [
        f"model: n = {res.n}, m = {res.m}, offset {res.offset}, {res.method}; "
        f"{data.samples} rows ({data.samples * T:g} s), estimation rows 1..{val.start}, "
        f"validation {val.start + 1}..{val.stop} (simulation from the measured outputs)",
    ]
    if getattr(data, "filled", ()):
        rows = ", ".join(f"{row}" + (f" (x{k})" if k > 1 else "") for row, k in data.filled)
        lines.append(
            f"filled {sum(k for _, k in data.filled)} missed cycles after rows {rows}: inputs "
            "held, outputs interpolated"
        )
    for i, name in enumerate(outputs):
        w = res.whiteness[i]
        cross = ", ".join(
            f"{inputs[j]} {'ok' if c.passed else 'FAIL'} (max {c.worst:.2f}, {c.outside} lags out)"
            for j, c in enumerate(res.cross[i])
        )
        lines.append(
            f"{name}: validation fit {res.fit[i]:.1f} % "
            f"(estimation {res.fit_estimation[i]:.1f} %); "
            f"residuals white: {'yes' if w.passed else 'no'} (max |r| {w.worst:.2f}, band "
            f"{w.bound:.2f}, {w.outside} of 25 lags out); input-residual correlation: {cross}"
        )
    gains = "; ".join(
        f"{o}/{u} {res.gains[i, j]:.4g}"
        for i, o in enumerate(outputs)
        for j, u in enumerate(inputs)
    )
    lines.append(f"static gains: {gains}")
    taus = [f"{t:.3g}" for t in res.time_constants.tolist() if np.isfinite(t)]
    lines.append(
        "time constants (s, of the poles, longest first): "
        + (", ".join(taus) if taus else "none (integrating or unstable)")
    )
    if res.grid:
        grid = ", ".join(f"n{g['n']} m{g['m']} {g['mean_fit']:.1f} %" for g in res.grid)
        lines.append(f"orders tried (mean validation fit): {grid}")
    if not all(w.passed for w in res.whiteness):
        lines.append(
            "note: residuals that are not white say the noise is not the ARX equation error "
            "(sensor noise never is); the validation fit is what the controller's "
            "predictions rely on"
        )
    return lines


def model_toml(res: Any, data: Any, cfg: Any, source: str) -> str:
    """An ARX model file (``plant-emulator arx --model``, ``simulate --plant arx:``).

    Raises
    ------
    ValueError
        The model has no steady state, or its operating point is outside a range (the
        file would not load).
    """
    from .loopfile import format_prior

    u0 = data.u[: max(res.n, res.m) + 1].mean(axis=0)
    r = res.A.shape[1]
    try:
        y0 = np.linalg.solve(np.eye(r) - res.A.sum(axis=0), res.B.sum(axis=0) @ u0 + res.c)
    except np.linalg.LinAlgError:
        raise ValueError("the model has no steady state (I - sum A is singular)") from None
    for i, o in enumerate(cfg.outputs):
        lo, hi = o.range
        if not (np.isfinite(y0[i]) and lo <= y0[i] <= hi):
            raise ValueError(
                f"the model's operating point {o.name} = {y0[i]:.6g} (its rest for the first "
                f"inputs of the data) is outside the output's range [{lo:g}, {hi:g}]"
            )
    n = res.A.shape[0]
    companion = np.zeros((n * r, n * r))
    companion[:r, :] = np.concatenate(list(res.A), axis=1)
    companion[r:, :-r] = np.eye((n - 1) * r)
    radius = float(np.max(np.abs(np.linalg.eigvals(companion))))
    if not radius < 1.0:  # the emulator and the simulator refuse such a file
        raise ValueError(f"the model is unstable (largest pole |z| = {radius:.6g}, must be < 1)")
    noise = float(np.mean(np.std(res.y_val - res.y_sim, axis=0)))
    block = format_prior(res.A, res.B).split("\n", 1)[1]
    outs = "\n".join(
        f'[[outputs]]\nname = "{o.name}"\nunit = "{o.unit}"\n'
        f"range = [{o.range[0]!r}, {o.range[1]!r}]\ny0 = {float(y0[i])!r}\n"
        for i, o in enumerate(cfg.outputs)
    )
    ins = "\n".join(
        f'[[inputs]]\nname = "{p.name}"\nunit = "{p.unit}"\n'
        f"range = [{p.range[0]!r}, {p.range[1]!r}]\nu0 = {float(u0[j])!r}\n"
        for j, p in enumerate(cfg.inputs)
    )
    text = (
        f"# ARX model identified by apc-gateway identify from {source}\n"
        f"# y(k) - y0 = sum A_i (y(k-i) - y0) + sum B_i (u(k-i) - u0) + noise\n"
        "# noise_std: the spread of the validation's simulation error\n"
        f'name = "{cfg.name}"\nsample_time_s = {data.period_s!r}\nnoise_std = {noise:.4g}\n'
        f"{block}\n"
        f"{outs}\n{ins}"
    )
    return text


def _plot(path: Path, res: Any, data: Any, outputs: list[str], units: list[str]) -> str | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "no plot: matplotlib is not installed (pip install 'apc-gateway[plot]')"
    r = len(outputs)
    t = data.period_s * np.arange(res.validation.start, res.validation.stop)
    fig, axes = plt.subplots(r, 1, figsize=(9, 2.6 * r), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, res.y_val[:, i], lw=1.0, label="measured")
        ax.plot(t, res.y_sim[:, i], lw=1.2, label=f"simulated (fit {res.fit[i]:.1f} %)")
        ax.set_ylabel(f"{outputs[i]} [{units[i]}]" if units[i] else outputs[i])
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time since the start of the data [s]")
    fig.suptitle(f"validation: n = {res.n}, m = {res.m}, {res.offset}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return None


def identify_command(args: argparse.Namespace) -> int:
    """Run ``identify`` (see the module docstring for the exit codes)."""
    from apc_gateway.config import ConfigError, load_loop_config
    from apc_gateway.config.checks import warnings_for
    from apc_gateway.datafile import DataFileError, read_datafile

    from .dataset import IdentificationError, identification_data
    from .identify import identify
    from .loopfile import LoopFileError, format_prior, updated_loop_text, write_loop_text

    try:
        cfg = load_loop_config(args.loop)
    except ConfigError as exc:
        for line in exc.errors:
            print(line, file=sys.stderr)
        return 2
    try:
        df = read_datafile(args.data)
    except DataFileError as exc:
        return _fail(str(exc))
    c = cfg.controller
    try:
        if args.fill_gaps < 0:
            return _fail(f"--fill-gaps {args.fill_gaps}: must be >= 0")
        data = identification_data(
            df,
            cfg,
            start_s=args.start,
            end_s=args.end,
            orders=(3, 3) if args.orders else None,
            fill_gaps=args.fill_gaps,
        )
        res = identify(
            data, c.n, c.m, c.offset, validation=args.validation, select_orders=args.orders
        )
    except IdentificationError as exc:
        return _fail(f"{args.data}: {exc}")
    outputs = list(data.outputs)
    inputs = list(data.inputs)
    if not res.finite:
        return _fail(f"{args.data}: the fit has non-finite coefficients: nothing written")
    comment = [
        f"identified by apc-gateway identify from {args.data.name}: validation fit "
        + ", ".join(f"{o} {f:.1f} %" for o, f in zip(outputs, res.fit.tolist(), strict=True))
    ]
    try:
        block = format_prior(res.A, res.B, comment)
        text = args.loop.read_text(encoding="utf-8-sig")  # written back without a BOM
        new_text = updated_loop_text(text, res.A, res.B, n=res.n, m=res.m, comment=comment)
    except (LoopFileError, OSError) as exc:
        return _fail(f"{args.loop}: {exc}")
    problems, warnings = _check(new_text, args.loop, warnings_for)
    plot_note = None
    if args.plot is not None:
        try:
            plot_note = _plot(args.plot, res, data, outputs, [o.unit for o in cfg.outputs])
        except (OSError, ValueError) as exc:  # ValueError: a suffix matplotlib cannot write
            return _fail(f"--plot {args.plot}: {exc}: nothing written")
    if args.model_out is not None:
        try:
            text = model_toml(res, data, cfg, args.data.name)
            args.model_out.write_text(text, encoding="utf-8")
        except ValueError as exc:
            return _fail(f"--model-out {args.model_out}: {exc}: nothing written")
        except OSError as exc:
            return _fail(f"--model-out {args.model_out}: {exc}")
    wrote = False
    if args.write and not problems:
        try:
            write_loop_text(args.loop, new_text)
            wrote = True
        except OSError as exc:
            return _fail(f"{args.loop}: cannot write: {exc}")
    if args.json:
        doc = _as_json(res, outputs, inputs, problems, warnings, wrote, block)
        doc["filled"] = [list(f) for f in data.filled]
        print(json.dumps(doc))
    else:
        for line in report_lines(res, data, outputs, inputs):
            print(line)
        for line in warnings:
            print(f"check: {line}")
        if plot_note:
            print(plot_note)
        elif args.plot is not None:
            print(f"plot: {args.plot}")
        if args.model_out is not None:
            print(f"model file: {args.model_out}")
        if wrote:
            print(f"{args.loop}: [controller.prior] written (n = {res.n}, m = {res.m})")
        elif not problems:
            print("" if args.write else "\n" + block.rstrip())
    for line in problems:
        print(f"{args.loop}: {line}", file=sys.stderr)
    if problems:
        print(
            f"{_PROG}: the identified model fails the loop file's checks: nothing written",
            file=sys.stderr,
        )
        return 1
    return 0


def _check(text: str, path: Path, warnings_for: Any) -> tuple[list[str], list[str]]:
    """The invariants ``apc-gateway check`` applies, on the loop file with the new prior."""
    from apc_gateway.config import ConfigError, load_loop_config

    with tempfile.TemporaryDirectory(prefix="apc-identify-") as tmp:
        probe = Path(tmp) / path.name
        probe.write_text(text, encoding="utf-8")
        try:
            new_cfg = load_loop_config(probe)
        except ConfigError as exc:
            return [line.replace(str(probe), str(path)) for line in exc.errors], []
    warnings = [
        w.split(": warning: ", 1)[-1]
        for w in warnings_for(new_cfg, path=path, speed=1.0)
        if "controller" in w
    ]
    return [], warnings


def _as_json(
    res: Any,
    outputs: list[str],
    inputs: list[str],
    problems: list[str],
    warnings: list[str],
    wrote: bool,
    block: str,
) -> dict[str, Any]:
    return {
        "n": res.n,
        "m": res.m,
        "offset": res.offset,
        "method": res.method,
        "outputs": {
            o: {
                "fit_pct": float(res.fit[i]),
                "fit_estimation_pct": float(res.fit_estimation[i]),
                "white": res.whiteness[i].passed,
                "whiteness_max": res.whiteness[i].worst,
                "cross_ok": {inputs[j]: c.passed for j, c in enumerate(res.cross[i])},
                "gains": {inputs[j]: float(res.gains[i, j]) for j in range(len(inputs))},
            }
            for i, o in enumerate(outputs)
        },
        "time_constants_s": [float(t) for t in res.time_constants if np.isfinite(t)],
        "A": res.A.tolist(),
        "B": res.B.tolist(),
        "grid": res.grid,
        "problems": problems,
        "warnings": warnings,
        "written": wrote,
        "prior": block,
    }
