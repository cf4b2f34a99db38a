"""Settings of a loop file that cannot work together: the errors found across keys.

Each function returns one ``"key.path: reason"`` line per problem; :class:`LoopConfig`
raises them as validation errors, so ``check`` and ``run`` refuse the file alike. What is
legal but risky is :mod:`apc_gateway.config.checks`' business (warnings).
"""

from __future__ import annotations

import ipaddress
import math
from pathlib import PurePath
from typing import TYPE_CHECKING

import numpy as np

from apc_gateway.control import (
    AdaptationSettings,
    ArxModel,
    ControlError,
    LawStatus,
    ReferenceModel,
    factorize_law,
    incremental_to_absolute,
    prediction_coefficients,
)

if TYPE_CHECKING:
    from .models import LoopConfig, Register

__all__ = [
    "FLOAT32_EXACT",
    "MAX_COEFFICIENT",
    "check_prior_shape",
    "exposed_endpoints",
    "hard_problems",
    "parameter_count",
    "prior_analysis",
    "register_misfit",
]

FLOAT32_EXACT = 2**24
"""Largest integer a float32 register holds exactly (and every integer below it)."""

MAX_COEFFICIENT = 1e6
"""Largest magnitude of a prior ARX coefficient."""

_FLOAT32_MAX = 3.4028234663852886e38
_INT_RANGES = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}
_EXPLOSIVE_GROWTH = 100.0  # free-response growth over the horizon that no law survives


def _an(word: str) -> str:
    return f"{'an' if word.startswith('int') else 'a'} {word}"


def register_misfit(reg: Register, values: np.ndarray, *, exact: bool = False) -> str | None:
    """Why engineering ``values`` cannot be written to ``reg``, or None when they can.

    Parameters
    ----------
    reg : Register
        Type, ``scale`` and ``offset`` (``raw = (value - offset) / scale``).
    values : ndarray, shape (k,)
        Engineering values, e.g. the ends of a range or every heartbeat count.
    exact : bool
        The values are codes or counts: each must be written as exactly that number.
    """
    with np.errstate(all="ignore"):
        raw = (np.asarray(values, dtype=float) - reg.offset) / reg.scale
    lo, hi = float(raw.min()), float(raw.max())
    span = f"raw {lo:.6g}..{hi:.6g}"
    if reg.scale != 1 or reg.offset != 0:
        span += f" with scale {reg.scale:g}, offset {reg.offset:g}"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{span} overflows"
    if reg.type == "bool":
        if exact and np.isin(raw, (0.0, 1.0)).all():
            return None
        return "a coil holds only 0 or 1"
    if reg.type == "float32":
        limit = FLOAT32_EXACT if exact else _FLOAT32_MAX
        if max(abs(lo), abs(hi)) > limit:
            what = "exact integers of a float32 end at" if exact else "a float32 ends at"
            return f"needs {span}; {what} {limit:.7g}"
        if exact and not (raw == np.round(raw)).all():
            return f"needs {span}: not whole numbers"
        return None
    ilo, ihi = _INT_RANGES[reg.type]
    if exact and not (raw == np.round(raw)).all():
        return f"needs {span}: not whole numbers"
    if round(lo) < ilo or round(hi) > ihi:
        return f"needs {span}; {_an(reg.type)} holds {ilo}..{ihi}"
    return None


def check_prior_shape(
    value: list, shape: tuple[int, int, int], where: str, order: str, column: str
) -> None:
    """Refuse a prior matrix stack (nested lists) that is not ``shape``: name what is ragged.

    Parameters
    ----------
    value : list
        ``A`` (n, r, r) or ``B`` (m, r, s) as nested lists.
    shape : tuple of int
        The shape it must have.
    where : str
        Its key path.
    order, column : str
        Names of the order (``"n"``/``"m"``) and of the column signal (``"output"``/``"input"``).

    Raises
    ------
    ValueError
        Naming the first matrix or row of the wrong length.
    """
    n, rows, cols = shape
    size = f"{order} x outputs x {column}s = {n} x {rows} x {cols}"
    if len(value) != n:
        raise ValueError(f"{where}: has {len(value)} matrices, need {n} ({size})")
    for i, matrix in enumerate(value):
        if len(matrix) != rows:
            raise ValueError(
                f"{where}[{i}]: has {len(matrix)} rows, need {rows}, one per output ({size})"
            )
        for j, row in enumerate(matrix):
            if len(row) != cols:
                raise ValueError(
                    f"{where}[{i}][{j}]: has {len(row)} entries, need {cols}, one per "
                    f"{column} ({size})"
                )


def _register_problems(cfg: LoopConfig) -> list[str]:
    if cfg.plant.protocol != "modbus":
        return []
    out: list[str] = []
    hb = cfg.heartbeat
    if hb is not None and hb.modbus is not None:
        why = register_misfit(hb.modbus, np.arange(hb.modulo, dtype=float), exact=True)
        if why is not None:
            hint = ""
            if hb.modbus.type in _INT_RANGES and hb.modbus.scale == 1 and hb.modbus.offset == 0:
                hint = f"; use modulo <= {_INT_RANGES[hb.modbus.type][1] + 1}"
            out.append(
                f"heartbeat.modulo: counting 0..{hb.modulo - 1} does not fit the "
                f"{hb.modbus.type} heartbeat.modbus ({why}): the first count past it makes "
                f"the whole write of the cycle fail, commands included{hint}"
            )
    if cfg.mode.modbus is not None:
        reg = cfg.mode.modbus
        codes = np.array(sorted(cfg.mode.codes.values()), dtype=float)
        why = register_misfit(reg, codes, exact=True)
        if why is not None:
            shown = ", ".join(f"{k} = {v}" for k, v in cfg.mode.codes.items())
            out.append(f"mode.codes: {shown} do not fit the {reg.type} mode.modbus ({why})")
    ack = getattr(cfg, "ack", None)
    if ack is not None and ack.modbus is not None:
        why = register_misfit(ack.modbus, np.array([0.0]), exact=True)
        if why is not None:
            out.append(
                f"ack.modbus: the gateway clears the acknowledgement by writing 0 ({why}): "
                "that write would fail, commands included"
            )
    for i, o in enumerate(cfg.outputs):
        if o.modbus is not None and o.modbus.type == "bool":
            out.append(
                f"outputs[{i}].modbus: a controlled variable is a number, not a "
                f"{o.modbus.table} bit"
            )
        for key in ("low_limit_modbus", "high_limit_modbus"):
            reg = getattr(o, key)
            why = None if reg is None else register_misfit(reg, np.array(o.range))
            if why is not None:
                out.append(
                    f"outputs[{i}].{key}: limits in the range [{o.range[0]:g}, "
                    f"{o.range[1]:g}] do not fit the {reg.type} register ({why})"
                )
        sp = o.setpoint_modbus
        if sp is not None:
            lo, hi = o.setpoint_range or o.range
            why = register_misfit(sp, np.array([lo, hi]))
            if why is not None:
                key = "setpoint_range" if o.setpoint_range is not None else "range"
                out.append(
                    f"outputs[{i}].{key}: setpoints [{lo:g}, {hi:g}] do not fit the "
                    f"{sp.type} outputs[{i}].setpoint_modbus ({why})"
                )
    for i, inp in enumerate(cfg.inputs):
        if inp.modbus is None:
            continue
        lo, hi = inp.range
        why = register_misfit(inp.modbus, np.array([lo, hi]))
        if why is not None:
            out.append(
                f"inputs[{i}].range: commands [{lo:g}, {hi:g}] do not fit the "
                f"{inp.modbus.type} inputs[{i}].modbus ({why}): such a command makes the "
                "whole write of the cycle fail"
            )
    return out


def _is_loopback(endpoint: str) -> bool:
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.split("#", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name or a wildcard: reachable from elsewhere


def exposed_endpoints(cfg: LoopConfig) -> list[str]:
    """Zenoh endpoints (and multicast scouting) through which other hosts reach the loop."""
    t = cfg.telemetry
    out = [ep for ep in (*t.listen, *t.connect) if not _is_loopback(ep)]
    if t.multicast_scouting:
        out.append("the LAN (multicast scouting)")
    return out


def _telemetry_problems(cfg: LoopConfig) -> list[str]:
    t = cfg.telemetry
    if not (t.enabled and t.commands.enabled) or t.config_file is not None:
        return []
    exposed = exposed_endpoints(cfg)
    if not exposed:
        return []
    return [
        f"telemetry.commands.enabled: anyone who reaches {', '.join(exposed)} could switch "
        "the loop's mode and setpoints: give a telemetry.config_file with access control "
        "(docs/zenoh-security.md) or listen on 127.0.0.1 only"
    ]


def parameter_count(cfg: LoopConfig) -> int:
    """Parameters the adaptation estimates: ``r n + s m`` (+1 with a bias)."""
    c = cfg.controller
    d = len(cfg.outputs) * c.n + len(cfg.inputs) * c.m
    return d + (1 if c.offset == "bias" else 0)


def prior_analysis(cfg: LoopConfig) -> tuple[float, float, LawStatus, float]:
    """The prior model as the controller will use it.

    Returns
    -------
    rho : float
        Largest pole magnitude of the modelled dynamics (of the increments for
        ``offset = "delta"``).
    growth : float
        Largest free-response growth over the horizon (``rho_abs ** horizon``) of the model
        the law predicts with; ``inf`` when the prediction coefficients are not finite.
    status : LawStatus
        How the law factorises the prior's ``H^(Np)``.
    rcond : float
        Its reciprocal condition number.
    """
    c = cfg.controller
    if c.prior is None:
        raise ControlError("the loop file has no [controller.prior]")
    A, B = np.array(c.prior.A, dtype=float), np.array(c.prior.B, dtype=float)
    model = ArxModel(A, B)
    rho = float(np.max(np.abs(model.poles()), initial=0.0))
    absolute = ArxModel(*incremental_to_absolute(A, B)) if c.offset == "delta" else model
    rho_abs = float(np.max(np.abs(absolute.poles()), initial=0.0))
    with np.errstate(all="ignore"):
        coeffs = prediction_coefficients(absolute, c.horizon)
        finite = all(np.isfinite(x).all() for x in (coeffs.E, coeffs.G, coeffs.H))
        growth = rho_abs**c.horizon if finite else math.inf
        law = factorize_law(coeffs.H, c.rcond_min) if finite else None
    if law is None:
        return rho, growth, LawStatus.SINGULAR, 0.0
    return rho, growth, law.status, law.rcond


def _prior_problems(cfg: LoopConfig) -> list[str]:
    c = cfg.controller
    if c.prior is None:
        return []
    for key in ("A", "B"):
        arr = np.array(getattr(c.prior, key), dtype=float)
        big = np.argwhere(np.abs(arr) > MAX_COEFFICIENT)
        if big.size:
            i, j, k = (int(x) for x in big[0])
            return [
                f"controller.prior.{key}[{i}][{j}][{k}]: {arr[i, j, k]:.6g} is beyond "
                f"+-{MAX_COEFFICIENT:g}: no plant model has such a coefficient (a unit or "
                "exponent typo?)"
            ]
    try:
        rho, growth, status, _ = prior_analysis(cfg)
    except (ControlError, np.linalg.LinAlgError) as exc:
        return [f"controller.prior: {exc}"]
    out: list[str] = []
    if growth > _EXPLOSIVE_GROWTH:
        out.append(
            f"controller.prior: the model's predictions grow by {growth:.3g} over the "
            f"horizon of {c.horizon} samples (largest pole {rho:.4g}): the law would act on "
            "exploding predictions"
        )
    elif status is LawStatus.SINGULAR and not c.adaptation.enabled:
        out.append(
            f"controller.prior.B: the model has no gain on the outputs within the horizon "
            f"of {c.horizon} samples (H is singular) and adaptation is off: the law can "
            "never move the inputs (a dead time longer than the horizon?)"
        )
    return out


def _driver_problems(cfg: LoopConfig) -> list[str]:
    c = cfg.controller
    drivers = c.driver if isinstance(c.driver, list) else [c.driver]
    out: list[str] = []
    for k, d in enumerate(drivers):
        key = f"controller.driver[{k}]" if isinstance(c.driver, list) else "controller.driver"
        try:
            if d.kind == "first_order":
                ReferenceModel.first_order(d.tau_s, cfg.period_s)
            else:
                ReferenceModel.second_order(d.tau_s, d.zeta, cfg.period_s)
        except ControlError as exc:
            out.append(f"{key}.tau_s: {d.kind} with tau_s = {d.tau_s:g} s: {exc}")
    return out


def _adaptation_problems(cfg: LoopConfig) -> list[str]:
    a = cfg.controller.adaptation
    if not a.enabled:
        return []
    out: list[str] = []
    try:
        AdaptationSettings(
            forgetting=a.forgetting, p0=a.p0, trace_max=a.trace_max, reset_holdoff=a.reset_holdoff
        )
    except ControlError as exc:
        out.append(f"controller.adaptation: {exc}")
    d = parameter_count(cfg)
    if a.forgetting < 1.0 and 1.0 / (1.0 - a.forgetting) < d:
        out.append(
            f"controller.adaptation.forgetting: {a.forgetting:g} remembers about "
            f"{1.0 / (1.0 - a.forgetting):.3g} samples, fewer than the {d} parameters it "
            f"estimates: the model is never determined (use >= {1.0 - 1.0 / d:.4g}; "
            "0.98-0.995 is usual)"
        )
    return out


def _persistence_problems(cfg: LoopConfig) -> list[str]:
    p = cfg.persistence.path
    if p is None:
        return []
    if PurePath(p).name in ("", ".", "..") or p.endswith(("/", "\\")):
        return [f"persistence.path: {p[:60]!r} names a directory, not a state file"]
    return []


def hard_problems(cfg: LoopConfig) -> list[str]:
    """Every cross-key problem of a loop file whose shapes are consistent.

    Returns
    -------
    list of str
        ``"key.path: reason"`` lines, empty when the file can work.
    """
    return (
        _register_problems(cfg)
        + _telemetry_problems(cfg)
        + _prior_problems(cfg)
        + _driver_problems(cfg)
        + _adaptation_problems(cfg)
        + _persistence_problems(cfg)
    )
