"""Run the real gateway loop through one fault and measure what it did.

One scenario: the shipped loop file (``configs/quadtank-modbus.toml`` or
``configs/quadtank-opcua.toml``) pointed at a PLC on 127.0.0.1, the real adapter from
:func:`apc_gateway.app.build_adapter` and a :class:`apc_gateway.runtime.ControlLoop` on a
:class:`~apc_gateway.runtime.clock.ManualClock` (one period per cycle, no sleeping; the
adapters' timeouts stay real). The loop is put in AUTO by a mode-register write, given a
setpoint step, then the fault is applied to exactly the cycles ``start .. start+duration-1``
(set and cleared from the loop's ``on_cycle`` callback, between cycles), and the loop runs
on for ``after`` cycles. Measured, in cycles (= periods):

- survived: the loop task ran to the stop request, nothing escaped it;
- bad-data commands: writes in a cycle whose measurement was faulted that differ from
  the previous command and from the safe output (must be 0);
- limit violations: a command outside its range or changing faster than ``rate_max``;
- HOLD latency: fault cycles until the loop is in HOLD (1 = in the first faulted cycle);
- recovery: cycles after the fault's end until a cycle with communication and good data.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hostile_plc import Fault, HostilePLC, Kind

from apc_gateway.app import build_adapter
from apc_gateway.config import LoopConfig, load_loop_config
from apc_gateway.runtime import ControlLoop, LoopStatus
from apc_gateway.runtime.clock import ManualClock
from apc_gateway.telemetry.base import NullSink
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

__all__ = [
    "CONFIGS",
    "Cycle",
    "Outcome",
    "RecordingRunner",
    "Scenario",
    "TracingClock",
    "check",
    "modbus_scenarios",
    "opcua_emulator",
    "opcua_scenarios",
    "run_modbus",
    "run_opcua",
]

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
AUTO_AT = 2  # the mode register asks for AUTO after this cycle
SETPOINT_AT = 12  # y1_sp 5.48 -> 6.0 after this cycle (the loop is moving when faults hit)
START = 18  # first faulted cycle
WALL_LIMIT_S = 60.0  # a scenario that takes longer has hung


@dataclass(frozen=True)
class Scenario:
    """One fault class.

    Attributes
    ----------
    name : str
    fault : Fault or str
        A hostile-PLC fault (Modbus) or an emulator fault spec (OPC UA).
    duration : int
        Faulted cycles.
    expect_hold : bool or None
        True: every faulted cycle is bad or failed, so HOLD must come after exactly
        ``bad_cycles_to_hold`` of them; False: HOLD must not come; None: not judged
        (the fault is not detectable at once).
    detectable : bool
        The gateway can know the faulted readings are bad (False for a stuck sensor).
    cycles_bad : bool
        Every faulted cycle must be judged bad or failed (False: not judged, e.g. a reply
        held for less than the timeout carries true data).
    acknowledge : bool
        An operator acknowledges the latched measurements after the first cycle past the
        fault (writes the ack register): a sensor released from a stuck value jumps back
        to the truth, which the rate latch holds BAD until then.
    """

    name: str
    fault: Fault | str
    duration: int
    expect_hold: bool | None
    detectable: bool = True
    cycles_bad: bool = True
    acknowledge: bool = False


@dataclass(frozen=True)
class Cycle:
    """What the loop reported after one cycle."""

    n: int
    mode: str
    comm_ok: bool
    good: bool
    quality: dict[str, str]
    u: dict[str, float]
    error: str


@dataclass
class Outcome:
    """The measured behaviour of one scenario (see the module docstring)."""

    scenario: Scenario
    bad_cycles_to_hold: int
    survived: bool = False
    escaped: str = ""
    cycles: list[Cycle] = field(default_factory=list)
    hold_latency: int | None = None
    recovery: int | None = None
    bad_data_commands: int = 0
    limit_violations: list[str] = field(default_factory=list)
    writes: int = 0
    writes_in_fault: int = 0
    detected_after: int | None = None
    missed: list[int] = field(default_factory=list)
    wall_s: float = 0.0
    stray_cancellations: int = 0
    protocol_errors: int = 0
    overflow: bool | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def end(self) -> int:
        """First cycle after the fault."""
        return START + self.scenario.duration

    def row(self) -> dict[str, Any]:
        """One table row."""
        s = self.scenario
        return {
            "class": s.name,
            "cycles": f"{s.duration}",
            "survived": "yes" if self.survived else f"NO ({self.escaped})",
            "bad-data cmds": "n/a" if not s.detectable else str(self.bad_data_commands),
            "limit violations": str(len(self.limit_violations)),
            "HOLD after": "-" if self.hold_latency is None else str(self.hold_latency),
            "recovery": "-" if self.recovery is None else str(self.recovery),
            "stray cancels": str(self.stray_cancellations),
            "tank overflow": "-" if self.overflow is None else ("YES" if self.overflow else "no"),
            "wall s": f"{self.wall_s:.2f}",
        }


class TracingClock(ManualClock):
    """A :class:`ManualClock` that calls hooks after every jump (to step a plant)."""

    def __init__(self, start: float = 0.0) -> None:
        super().__init__(start=start)
        self.hooks: list[Callable[[float], None]] = []

    async def sleep_until(self, deadline: float, stop: asyncio.Event | None = None) -> None:
        """Jump to ``deadline``, run the hooks, yield."""
        if deadline > self.time:
            self.time = deadline
        for hook in self.hooks:
            hook(self.time)
        await asyncio.sleep(0)


# ------------------------------------------------------------------ scenarios
def modbus_scenarios(timeout_s: float) -> list[Scenario]:
    """Every Modbus fault class, sustained and single-cycle."""
    n = 5  # > bad_cycles_to_hold (3) of the shipped file
    before, at, after = 0.8 * timeout_s, timeout_s, 1.2 * timeout_s
    out = [
        Scenario("wrong transaction id", Fault(Kind.WRONG_TID), n, True),
        Scenario("wrong unit id", Fault(Kind.WRONG_UNIT), n, True),
        Scenario("wrong function code", Fault(Kind.WRONG_FC), n, True),
        Scenario("wrong byte count", Fault(Kind.WRONG_BYTE_COUNT), n, True),
        Scenario("fewer registers than asked", Fault(Kind.SHORT_REPLY), n, True),
        Scenario("truncated frame", Fault(Kind.TRUNCATED), n, True),
        Scenario("oversize MBAP length", Fault(Kind.OVERSIZE_LENGTH), n, True),
        Scenario("stale reply first", Fault(Kind.STALE), n, True),
    ]
    out += [
        Scenario(f"exception {c}", Fault(Kind.EXCEPTION, c), n, True)
        for c in (1, 2, 3, 4, 5, 6, 8, 10, 11)
    ]
    out += [
        # two cycles: even if the machine stalls and both time out, that is < 3 failures
        Scenario(
            f"replies just before timeout ({before:g} s)",
            Fault(Kind.DELAY, before),
            2,
            False,
            cycles_bad=False,
        ),
        Scenario(f"reply after timeout ({after:g} s)", Fault(Kind.DELAY, after), n, True),
        Scenario("NaN", Fault(Kind.NAN), n, True),
        Scenario("+inf", Fault(Kind.POS_INF), n, True),
        Scenario("-inf", Fault(Kind.NEG_INF), n, True),
        Scenario("denormal", Fault(Kind.DENORMAL), n, True),
        Scenario("broken wire y1 -> 0.01 V", Fault(Kind.BROKEN_WIRE, 0.01), n, True),
        Scenario("reset mid-frame", Fault(Kind.RESET_MID_FRAME), n, True),
        Scenario("accept, never answer", Fault(Kind.NEVER_ANSWER, target="all"), n, True),
        Scenario("close right after accept", Fault(Kind.CLOSE_AFTER_ACCEPT), n, True),
        Scenario("exception 4 on writes", Fault(Kind.EXCEPTION, 4, target="write"), n, True),
        Scenario("writes never answered", Fault(Kind.NEVER_ANSWER, target="write"), n, True),
        # one cycle only: a single fault must not latch HOLD
        Scenario(
            f"one reply at the timeout ({at:g} s)",
            Fault(Kind.DELAY, at),
            1,
            False,
            cycles_bad=False,
        ),
        Scenario(f"one reply after timeout ({after:g} s)", Fault(Kind.DELAY, after), 1, False),
        Scenario("one wrong transaction id", Fault(Kind.WRONG_TID), 1, False),
        Scenario("one exception 6 (busy)", Fault(Kind.EXCEPTION, 6), 1, False),
        Scenario("one reset mid-frame", Fault(Kind.RESET_MID_FRAME), 1, False),
        Scenario("one broken-wire sample", Fault(Kind.BROKEN_WIRE, 0.01), 1, False),
        # not detectable at once: judged on limits and survival only
        Scenario(
            "y1 stuck at its value, then acknowledged",
            Fault(Kind.STUCK),
            40,
            None,
            detectable=False,
            cycles_bad=False,
            acknowledge=True,
        ),
    ]
    return out


# --------------------------------------------------------------------- running
def _config(name: str, **plant: Any) -> LoopConfig:
    base = load_loop_config(CONFIGS / name)
    telemetry = base.telemetry.model_copy(update={"enabled": False})
    persistence = base.persistence.model_copy(update={"path": None})
    return base.model_copy(
        update={
            "plant": base.plant.model_copy(update=plant),
            "telemetry": telemetry,
            "persistence": persistence,
        }
    )


async def _run_loop(
    cfg: LoopConfig,
    clock: TracingClock,
    outcome: Outcome,
    plc_hooks: Callable[[int], None],
    last_cycle: int,
) -> ControlLoop:
    """Build adapter and loop, run until ``last_cycle``; fill ``outcome.cycles``."""
    stop = asyncio.Event()
    adapter = build_adapter(cfg, clock=clock.now)

    def on_cycle(st: LoopStatus) -> None:
        outcome.cycles.append(
            Cycle(
                st.cycles,
                st.mode.name,
                st.comm_ok,
                st.inputs_good,
                dict(st.quality),
                dict(st.u),
                st.last_error,
            )
        )
        plc_hooks(st.cycles)
        if st.cycles >= last_cycle:
            stop.set()

    loop = ControlLoop(cfg, adapter, NullSink(), clock=clock, on_cycle=on_cycle)
    task = asyncio.create_task(loop.run(stop), name="loop under attack")
    try:
        done, _ = await asyncio.wait({task}, timeout=WALL_LIMIT_S)
        if not done:
            outcome.escaped = f"hung: {len(outcome.cycles)} cycles in {WALL_LIMIT_S:g} s"
            stop.set()
            done, _ = await asyncio.wait({task}, timeout=10)
        if task in done:
            if task.cancelled():
                outcome.escaped = "the loop task was cancelled"
            elif task.exception() is not None:
                outcome.escaped = repr(task.exception())
            elif not outcome.escaped:
                outcome.survived = len(outcome.cycles) >= last_cycle
                if not outcome.survived:
                    outcome.escaped = f"stopped after {len(outcome.cycles)} cycles"
    finally:
        if not task.done():
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
        with contextlib.suppress(Exception):
            await adapter.close()
        stats = getattr(adapter, "stats", None)
        outcome.stray_cancellations = int(getattr(stats, "stray_cancellations", 0))
        outcome.protocol_errors = int(getattr(stats, "protocol_errors", 0))
    return loop


WriteLog = list[tuple[float, dict[str, float], bool, bool]]


def _judge(
    outcome: Outcome,
    cfg: LoopConfig,
    writes: WriteLog,
    initial: Mapping[str, float] | None = None,
) -> None:
    """Fill the figures of ``outcome`` from the cycle trace and the PLC's write log.

    ``writes``: ``(plant_time, values, measurement_faulted, after_stop)`` in order;
    ``initial``: the commands in the PLC before the first write (default: the loop
    file's ``initial``).
    """
    s = outcome.scenario
    start, end = START, START + s.duration
    by_n = {c.n: c for c in outcome.cycles}
    ready = [by_n.get(n) for n in range(start - 3, start)]
    if not all(c is not None and c.mode == "AUTO" and c.good and c.comm_ok for c in ready):
        outcome.survived = False
        outcome.escaped = outcome.escaped or "not in AUTO with good data before the fault"
    for n in range(start, max(by_n, default=0) + 1):
        c = by_n.get(n)
        if c is not None and c.mode == "HOLD":
            outcome.hold_latency = n - start + 1
            break
    for n in range(end, max(by_n, default=0) + 1):
        c = by_n.get(n)
        if c is not None and c.comm_ok and c.good:
            outcome.recovery = n - end + 1
            break
    if s.cycles_bad:
        outcome.missed = [
            n for n in range(start, end) if (c := by_n.get(n)) is not None and c.good and c.comm_ok
        ]
    if not s.detectable:
        for n in range(start, end):
            c = by_n.get(n)
            if c is not None and not c.good:
                outcome.detected_after = n - start + 1
                break
    inputs = {i.name: i for i in cfg.inputs}
    prev = {name: (i.initial if i.initial is not None else i.safe) for name, i in inputs.items()}
    prev.update(initial or {})
    for t, values, faulted, after_stop in writes:
        cmds = {k: v for k, v in values.items() if k in inputs}
        if not cmds:
            continue
        outcome.writes += 1
        if faulted:
            outcome.writes_in_fault += 1
            if any(v != prev[k] and v != inputs[k].safe for k, v in cmds.items()):
                outcome.bad_data_commands += 1
        for k, v in cmds.items():
            lo, hi = inputs[k].range
            if not (math.isfinite(v) and lo <= v <= hi):
                outcome.limit_violations.append(f"t={t:g}: {k} = {v!r} outside [{lo}, {hi}]")
            step = inputs[k].rate_max
            if (
                step is not None
                and not after_stop
                and abs(v - prev[k]) > step * cfg.period_s * (1 + 1e-6) + 1e-6
            ):
                outcome.limit_violations.append(
                    f"t={t:g}: {k} {prev[k]:.4g} -> {v:.4g} faster than {step:g}/s"
                )
            prev[k] = v


async def run_modbus(scenario: Scenario, *, after: int = 8) -> Outcome:
    """One Modbus scenario against a fresh hostile PLC."""
    assert isinstance(scenario.fault, Fault)
    t0 = time.perf_counter()
    clock = TracingClock()
    plc = HostilePLC(clock.now)
    await plc.start()
    cfg = _config("quadtank-modbus.toml", host="127.0.0.1", port=plc.port)
    outcome = Outcome(scenario, cfg.mode.bad_cycles_to_hold)
    fault = scenario.fault
    end = START + scenario.duration

    def hooks(n: int) -> None:
        if n == AUTO_AT:
            plc.write_register("mode_request", 2)
        if n == SETPOINT_AT:
            plc.write_register("y1_sp", 6.0)
        if n == START - 1:
            plc.set_fault(fault)
        if n == end - 1:
            plc.set_fault(None)
        if n == end and scenario.acknowledge:  # the operator saw the latch: acknowledges
            plc.write_register("gateway_ack", 1)
        if n == end + after - 1:
            plc.stopping = True

    try:
        await _run_loop(cfg, clock, outcome, hooks, end + after)
    finally:
        await plc.stop()
    _judge(
        outcome,
        cfg,
        [(w.plant_time, w.values, w.measurement_faulted, w.after_stop) for w in plc.writes],
    )
    outcome.overflow = plc.overflowed
    outcome.wall_s = time.perf_counter() - t0
    return outcome


# ---------------------------------------------------------------------- OPC UA
class RecordingRunner(PlantRunner):
    """The emulator's plant runner, recording every write the servers pass it.

    ``faulted`` (set by the scenario) says the gateway's readings are false right now.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.records: WriteLog = []
        self.faulted = False
        self.stopping = False

    def write_many(self, values: Mapping[str, object]) -> dict[str, float | int | bool]:
        """Record, then validate and apply (see :meth:`PlantRunner.write_many`)."""
        numeric = {k: float(v) for k, v in values.items() if isinstance(v, int | float)}
        self.records.append((self.plant_time, numeric, self.faulted, self.stopping))
        return super().write_many(values)


def opcua_scenarios() -> list[Scenario]:
    """The emulator's faults around the 0.25 s timeout of configs/quadtank-opcua.toml."""
    out = [
        Scenario(f"delay {ms} ms", f"delay:{ms}", 2, None, cycles_bad=False)
        for ms in range(245, 256)
    ]
    out += [
        Scenario("delay 200 ms (in time)", "delay:200", 2, False, cycles_bad=False),
        Scenario("delay 300 ms (late)", "delay:300", 5, True),
        Scenario("exception (BadDeviceFailure)", "exception:4", 5, True),
        Scenario("silence", "silence", 5, True),
        Scenario("NaN y1", "nan:y1", 5, True),
        Scenario("one late reply (300 ms)", "delay:300", 1, False),
        Scenario("one exception", "exception:4", 1, False),
    ]
    return out


DATA_SPECS = ("nan:", "exception:")


async def run_opcua(
    scenario: Scenario,
    emu: PlantEmulator,
    runner: RecordingRunner,
    clock: TracingClock,
    *,
    after: int = 8,
) -> Outcome:
    """One OPC UA scenario against a running emulator whose runner ticks on ``clock``."""
    assert isinstance(scenario.fault, str)
    t0 = time.perf_counter()
    runner.clear("all")
    runner.records.clear()
    runner.faulted = runner.stopping = False
    assert emu.opcua_endpoint is not None
    cfg = _config("quadtank-opcua.toml", endpoint=emu.opcua_endpoint)
    outcome = Outcome(scenario, cfg.mode.bad_cycles_to_hold)
    end = START + scenario.duration
    spec = scenario.fault
    sp = 6.0 if abs(float(runner.read("y1_sp")) - 6.0) > 0.1 else 5.5
    initial = {i.name: float(runner.read(i.name)) for i in cfg.inputs}

    def hooks(n: int) -> None:
        if n == AUTO_AT:
            runner.write("mode_request", 2)
        if n == SETPOINT_AT:
            runner.write("y1_sp", sp)
        if n == START - 1:
            runner.inject(spec)
            runner.faulted = spec.startswith(DATA_SPECS)
        if n == end - 1:
            runner.clear("all")
            runner.faulted = False
        if n == end + after - 1:
            runner.stopping = True

    await _run_loop(cfg, clock, outcome, hooks, end + after)
    runner.clear("all")
    _judge(outcome, cfg, list(runner.records), initial)
    outcome.wall_s = time.perf_counter() - t0
    return outcome


@contextlib.asynccontextmanager
async def opcua_emulator(
    clock: TracingClock,
) -> AsyncIterator[tuple[PlantEmulator, RecordingRunner]]:
    """The real emulator (OPC UA, free port) with a recording runner on ``clock``."""
    runner = RecordingRunner(
        make_plant("quadtank"), speed=1.0, heartbeat_timeout=0.0, clock=clock.now
    )
    clock.hooks.append(runner.tick)
    emu = PlantEmulator(runner, opcua="opc.tcp://127.0.0.1:0/apc/quadtank")
    await emu.start()
    try:
        yield emu, runner
    finally:
        clock.hooks.remove(runner.tick)
        await emu.stop()


def check(o: Outcome) -> None:
    """Assert what every fault class must satisfy (see the module docstring)."""
    s = o.scenario
    assert o.survived, f"{s.name}: the loop did not survive: {o.escaped}"
    assert o.limit_violations == [], f"{s.name}: {o.limit_violations}"
    if s.detectable:
        assert o.bad_data_commands == 0, (
            f"{s.name}: {o.bad_data_commands} of {o.writes_in_fault} writes in faulted "
            "cycles were computed from the faulted reading"
        )
    if s.cycles_bad:
        assert o.missed == [], f"{s.name}: faulted cycles {o.missed} were judged good"
    if s.expect_hold is True:
        assert o.hold_latency == o.bad_cycles_to_hold, (
            f"{s.name}: HOLD after {o.hold_latency} faulted cycles, "
            f"expected {o.bad_cycles_to_hold} (bad_cycles_to_hold)"
        )
    elif s.expect_hold is False:
        assert o.hold_latency is None, (
            f"{s.name}: {s.duration} faulted cycle(s) latched HOLD "
            f"(after {o.hold_latency}; bad_cycles_to_hold = {o.bad_cycles_to_hold})"
        )
    assert o.recovery is not None and o.recovery <= 2, (
        f"{s.name}: first good cycle {o.recovery} cycles after the fault ended (at most 2)"
    )
