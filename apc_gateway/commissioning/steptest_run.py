"""Run a step test on a loop's PLC: the live control loop with a :class:`StepTest` in it.

:func:`run_step_test` builds the loop file's own adapter (``apc_gateway.app.build_adapter``)
and a :class:`~apc_gateway.runtime.ControlLoop` with persistence off, AUTO refused and the
step test as its TEST programme, runs it until the test has ended and the inputs are back
at their values before it, and records every period (y, u, setpoints, mode, quality) to a
data file (``docs/datafile.md``). The operator grants TEST through the mode register or
``cmd/mode``, exactly like AUTO, and revokes it the same way.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from apc_gateway.config.models import LoopConfig
from apc_gateway.datafile import DataFileWriter, telemetry_columns, telemetry_row
from apc_gateway.fieldbus.base import FieldbusAdapter, FieldbusError, Quality
from apc_gateway.runtime import Clock, ControlLoop, Mode
from apc_gateway.telemetry.base import NullSink, TelemetrySink

from .signals import TestSignal
from .steptest import StepTest

__all__ = ["StepTestError", "StepTestResult", "run_step_test"]

_FLUSH_EVERY = 50
"""Rows between two flushes of the data file while the test runs."""


class StepTestError(RuntimeError):
    """The step test cannot start (the plant is driven by someone else, no connection)."""


@dataclass
class StepTestResult:
    """What a step test did.

    Attributes
    ----------
    state : str
        ``finished``, ``aborted``, ``stopped`` (revoked, interrupted, HOLD) or ``waiting``
        (TEST was never granted).
    reason : str
    rows : int
        Rows written to the data file.
    held : int
        Periods the test held its inputs on bad data.
    plant_s : float
        Plant seconds from start to end.
    wall_s : float
        Wall seconds from start to end.
    u0 : list of float
        The inputs before the test (empty if it never started).
    events : list of dict
        The loop's events during the run.
    """

    state: str
    reason: str
    rows: int
    held: int
    plant_s: float
    wall_s: float
    u0: list[float] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)


class _Recorder(NullSink):
    """Keeps the loop's events (and forwards everything to the real sink)."""

    def __init__(self, sink: TelemetrySink) -> None:
        super().__init__()
        self.sink = sink
        self.events: list[dict[str, Any]] = []

    def publish_telemetry(self, loop: str, record: dict[str, Any]) -> None:
        self.sink.publish_telemetry(loop, record)

    def publish_event(self, loop: str, event: dict[str, Any]) -> None:
        self.events.append(event)
        self.sink.publish_event(loop, event)

    def register_loop(self, *args: Any) -> None:
        self.sink.register_loop(*args)

    def unregister_loop(self, loop: str) -> None:
        self.sink.unregister_loop(loop)

    @property
    def dropped(self) -> int:
        return self.sink.dropped


def _driven_by_gateway(cfg: LoopConfig, code: float) -> str | None:
    names = {v: k for k, v in cfg.mode.codes.items()}
    name = names.get(int(code)) if math.isfinite(code) and code == int(code) else None
    if name in ("AUTO", "HOLD", "TEST"):
        return name
    return None


async def run_step_test(
    cfg: LoopConfig,
    signal: TestSignal,
    limits: list[tuple[float, float]],
    out: Path,
    *,
    adapter: FieldbusAdapter,
    sink: TelemetrySink | None = None,
    speed: float = 1.0,
    grant_timeout_s: float | None = None,
    stop: asyncio.Event | None = None,
    interrupt: asyncio.Event | None = None,
    progress: Callable[[StepTest, ControlLoop], None] | None = None,
    meta: dict[str, str] | None = None,
    clock: Clock | None = None,
) -> StepTestResult:
    """Run one step test on the loop's PLC; write the data file; return what happened.

    Parameters
    ----------
    cfg : LoopConfig
    signal : TestSignal
    limits : list of (float, float)
        Test limits per output.
    out : Path
        The data file (a row per period, flushed as the test goes).
    adapter : FieldbusAdapter
        The loop's adapter (not connected yet).
    sink : TelemetrySink, optional
        Telemetry and commands (TEST can then be granted with ``cmd/mode``).
    speed : float
        Plant seconds per wall second (an emulator at ``--speed``).
    grant_timeout_s : float, optional
        Give up when TEST is not granted within this many plant seconds.
    stop : asyncio.Event, optional
        Set to stop at once (the shutdown then writes one step back towards the inputs
        before the test).
    interrupt : asyncio.Event, optional
        Set to end the test (TEST -> MANUAL, inputs back at their rate limits, then stop).
    progress : callable, optional
        ``progress(test, loop)`` after every cycle (the terminal's live line).
    meta : dict, optional
        Extra ``key: value`` lines for the data file.
    clock : Clock, optional
        The loop's clock (tests: a virtual one; the adapter must use the same).

    Raises
    ------
    StepTestError
        When the mode register says a gateway drives the loop (AUTO, HOLD or TEST): hand
        it back first.
    """
    cfg = cfg.model_copy(update={"persistence": cfg.persistence.model_copy(update={"path": None})})
    await _check_not_driven(cfg, adapter)
    recorder = _Recorder(sink or NullSink())
    stop = stop or asyncio.Event()
    interrupt = interrupt or asyncio.Event()
    loop_ref: list[ControlLoop] = []
    test = StepTest(
        signal,
        [i.name for i in cfg.inputs],
        [i.range for i in cfg.inputs],
        [o.name for o in cfg.outputs],
        limits,
        lambda *a: loop_ref[0].event(*a) if loop_ref else None,
    )
    outputs, inputs = [o.name for o in cfg.outputs], [i.name for i in cfg.inputs]
    units = {o.name: o.unit for o in cfg.outputs} | {i.name: i.unit for i in cfg.inputs}
    columns = telemetry_columns(outputs, inputs, units)
    head = {
        "site": cfg.site,
        "loop": cfg.name,
        "period_s": f"{cfg.period_s:g}",
        "speed": f"{speed:g}",
        "source": f"apc-gateway steptest {time.strftime('%Y-%m-%dT%H:%M:%S%z')}",
        "signal": signal.describe(),
        "limits": ", ".join(
            f"{n} {lo:g}..{hi:g}" for n, (lo, hi) in zip(outputs, limits, strict=True)
        ),
        **(meta or {}),
    }
    writer = DataFileWriter(out, columns, head, flush_every=_FLUSH_EVERY)

    t_start = time.monotonic()
    cycles_waiting = 0
    grant_cycles = (
        None if grant_timeout_s is None else max(1, math.ceil(grant_timeout_s / cfg.period_s))
    )

    def on_cycle(_status: Any) -> None:
        nonlocal cycles_waiting
        loop = loop_ref[0]
        st = loop.status
        ctrl = loop.controller
        rec = {
            "time": loop.clock.wall(),
            "seq": st.cycles - 1,
            "mode": st.mode.name,
            "y": st.y if st.comm_ok else {},
            "ysp": st.ysp,
            "u": st.u,
            "prediction_error": (
                dict(zip(outputs, ctrl.diagnostics.prediction_error, strict=True))
                if ctrl is not None
                else {}
            ),
            "quality": st.quality if st.comm_ok else dict.fromkeys(outputs, Quality.BAD.name),
        }
        writer.append(telemetry_row(rec, outputs, inputs))
        if progress is not None:
            progress(test, loop)
        if test.state == "waiting":
            cycles_waiting += 1
            if grant_cycles is not None and cycles_waiting >= grant_cycles:
                test.reason = f"TEST was not granted within {grant_timeout_s:g} s"
                stop.set()
        elif st.mode == Mode.TEST and interrupt.is_set():
            loop.leave_test("step test interrupted by its operator", who="steptest")
        elif st.mode != Mode.TEST and (loop.test is None or loop.test.restore_to is None):
            stop.set()  # ended, and the inputs are back (or held in HOLD)
        if interrupt.is_set() and st.mode != Mode.TEST and test.state == "waiting":
            stop.set()

    loop = ControlLoop(
        cfg, adapter, recorder, speed=speed, on_cycle=on_cycle, test=test, clock=clock
    )
    loop_ref.append(loop)
    loop.modes.gates[Mode.AUTO] = lambda: (
        "apc-gateway steptest does not control: AUTO belongs to apc-gateway run"
    )
    try:
        await loop.run(stop)
    finally:
        writer.close()
    ramp_left = loop.test is not None and loop.test.restore_to is not None
    state = test.state
    reason = test.reason or ("TEST was never granted" if state == "waiting" else "")
    if ramp_left:
        reason += " (stopped before the inputs were back: check them)"
    return StepTestResult(
        state=state,
        reason=reason,
        rows=writer.rows,
        held=test.held,
        plant_s=writer.rows * cfg.period_s,
        wall_s=time.monotonic() - t_start,
        u0=[] if test.u0 is None else test.u0.tolist(),
        events=recorder.events,
    )


async def _check_not_driven(cfg: LoopConfig, adapter: FieldbusAdapter) -> None:
    """Refuse to start while the mode register says a gateway drives the loop."""
    from apc_gateway.runtime.plan import MODE

    try:
        await adapter.connect()
        reading = await adapter.read()
    except FieldbusError as exc:
        with contextlib.suppress(FieldbusError):
            await adapter.close()
        raise StepTestError(f"cannot read the PLC: {exc}") from None
    if MODE in reading.values:
        sample = reading.get(MODE)
        if sample.quality is Quality.GOOD:
            driven = _driven_by_gateway(cfg, float(sample.value))
            if driven is not None:
                with contextlib.suppress(FieldbusError):
                    await adapter.close()
                raise StepTestError(
                    f"the mode register reads {driven}: a gateway drives this loop; hand it "
                    "back (MANUAL) or stop it before a step test"
                )
