"""The control loop: read -> validate -> decide mode -> step/track -> write -> publish.

One :class:`ControlLoop` owns one loop file's cycle. It schedules against absolute
deadlines, sees only the fieldbus and telemetry interfaces, and never lets a fault escape:
communication loss, bad data and refused writes become quality flags, mode changes and
events; an exception of any class from an adapter or a callback is a fault of the cycle
(:mod:`apc_gateway.runtime.guard`). Faults are logged on the edge: once when they start,
once on recovery. The rules the PLC sees (heartbeat, mode register, hand-back on stop)
are in ``docs/plc-interface.md``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.control import MimoApc
from apc_gateway.control.errors import ControlError
from apc_gateway.fieldbus.base import FieldbusAdapter, FieldbusError, Quality, Reading
from apc_gateway.telemetry.base import NullSink, TelemetrySink

from .audit import audit_record, command_who, log_audit
from .clock import Clock, MonotonicClock, StopWaker
from .commands import CommandInbox
from .controller_factory import build_controller
from .fault_book import FaultBook
from .guard import ends_task
from .limits import OperatorLimits
from .loop_state import LoopPersistence
from .measurements import Measurements
from .mode_register import ModeRegister
from .modes import Mode, ModeMachine
from .operator_commands import apply_commands
from .plan import SignalPlan
from .reporting import snapshot, telemetry_record
from .schedule import PeriodicSchedule
from .setpoints import Setpoints
from .speed_check import MIN_WINDOW_S, SpeedCheck
from .test_mode import TestMode, TestProgramme

__all__ = ["ControlLoop", "LoopStatus"]

_log = logging.getLogger(__name__)

_COAST_CAP = 1_000_000
"""Cap of the coasting counters (the band grows with their square root)."""


@dataclass
class LoopStatus:
    """What the loop did last (read by telemetry, the state query and the watchdog)."""

    mode: Mode = Mode.MONITOR
    cycles: int = 0
    good_cycles: int = 0
    bad_cycles: int = 0  # completed cycles with bad data or a failed read (a counter)
    comm_ok: bool = False
    inputs_good: bool = False
    last_cycle_on_time: bool = True
    overruns: int = 0
    missed: int = 0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    last_error: str = ""
    warm_started: bool = False
    y: dict[str, float] = field(default_factory=dict)
    ysp: dict[str, float] = field(default_factory=dict)
    u: dict[str, float] = field(default_factory=dict)
    quality: dict[str, str] = field(default_factory=dict)
    latched: dict[str, str] = field(default_factory=dict)


class ControlLoop:
    """One MIMO-APC loop against one PLC.

    Parameters
    ----------
    config : LoopConfig
    adapter : FieldbusAdapter
        Reads :attr:`plan.reads <SignalPlan.reads>` and writes :attr:`SignalPlan.writes`.
    sink : TelemetrySink, optional
    clock : Clock, optional
        Monotonic time source (injectable for tests).
    speed : float
        Plant time per wall second (1 for a real plant; e.g. 20 against an emulator at
        ``--speed 20``): the wall period is ``period_s / speed``.
    state_path : Path, optional
        Persistence file; overrides ``config.persistence.path``.
    on_cycle : callable, optional
        Called with the :class:`LoopStatus` after every cycle (systemd watchdog, tests).
    phase : float
        Delay of the first deadline as a fraction of the period, in ``[0, 1)``, so that
        many loops in one process spread their requests over the period.
    check_speed : bool
        Read the plant's clock (``[plant] time_modbus``/``time_node``, when the loop file
        names one) and warn when it runs at another speed than `speed` (the service does;
        off by default, so an injected clock or a test double never trips it).
    test : TestProgramme, optional
        A step test: TEST can then be granted (:mod:`apc_gateway.runtime.test_mode`).
        Without one TEST is refused.
    """

    def __init__(
        self,
        config: LoopConfig,
        adapter: FieldbusAdapter,
        sink: TelemetrySink | None = None,
        *,
        clock: Clock | None = None,
        speed: float = 1.0,
        state_path: Path | None = None,
        on_cycle: Callable[[LoopStatus], None] | None = None,
        phase: float = 0.0,
        check_speed: bool = False,
        test: TestProgramme | None = None,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed!r}")
        if not 0.0 <= phase < 1.0:
            raise ValueError(f"phase must be in [0, 1), got {phase!r}")
        self.config = config
        self.name = config.name
        self.adapter = adapter
        self.sink = sink or NullSink()
        self.clock = clock or MonotonicClock()
        self.speed = float(speed)
        self.wall_period = config.period_s / self.speed
        self.plan = SignalPlan.from_config(config, plant_time=check_speed)
        if state_path is None and config.persistence.path is not None:
            state_path = Path(config.persistence.path)
        self.phase = phase
        self.on_cycle = on_cycle
        self.status = LoopStatus(mode=Mode[config.mode.initial])
        self.modes = ModeMachine(Mode[config.mode.initial], config.mode.bad_cycles_to_hold)
        self.faults = FaultBook(self.name, self.clock.now, self.event, _log)
        self.controller: MimoApc | None = None
        self.measurements = Measurements(config)
        self.mode_register = ModeRegister(
            {Mode[k]: v for k, v in config.mode.codes.items()}, self.event
        )
        self.persistence = LoopPersistence(self, state_path)
        self.setpoints = Setpoints(config, self.plan, self.faults, self.event, self.clock.now)
        self.limits = OperatorLimits(config, self.plan, self.event)
        self._u_ranges = [i.range for i in config.inputs]
        self._u_last: np.ndarray | None = None  # last input the plant was given by us
        # the inputs written in the last cycles, newest last (a frozen sensor's HOLD value)
        self._u_recent: deque[np.ndarray] = deque(maxlen=64)
        self._hold_from: np.ndarray | None = None
        self._safe = np.array([i.safe for i in config.inputs])
        self._T = config.period_s
        self._last_read: float | None = None  # plant time of the last reading
        self._rate_steps = np.array(  # largest move per period of each input
            [np.inf if i.rate_max is None else i.rate_max * config.period_s for i in config.inputs]
        )
        self._heartbeat = 0
        self._ack_seen: float | None = None
        self._speed_check = SpeedCheck(self.speed, max(MIN_WINDOW_S, 3 * self.wall_period))
        self._resync = 0
        self._gap = True  # the controller's histories must restart from measured data
        self._coasted = np.zeros(len(config.outputs), dtype=int)
        # operator commands over telemetry (runtime.commands); None: nothing subscribes
        self.commands: CommandInbox | None = (
            CommandInbox.for_loop(config, self.event) if config.telemetry.commands.enabled else None
        )
        self.test: TestMode | None = None
        if test is not None:
            self.test = TestMode(test, self._u_ranges, self._rate_steps, self.event)
            self.modes.gates[Mode.TEST] = self.test.refusal
        if config.controller.prior is None:
            self.modes.gates[Mode.AUTO] = lambda: (
                "the loop file has no [controller.prior] (apc-gateway steptest, then "
                "apc-gateway identify --write)"
            )

    @property
    def state_path(self) -> Path | None:
        """The persistence file, or None."""
        return self.persistence.path

    # ------------------------------------------------------------------ events
    def event(self, kind: str, severity: str, message: str, data: Mapping[str, Any]) -> None:
        """Publish one event on the loop's event channel (never blocks).

        An audit event (:data:`~apc_gateway.runtime.audit.AUDIT_KINDS`) is also written to
        the journal as a structured record (:func:`~apc_gateway.runtime.audit.log_audit`).
        """
        now = self.clock.wall()
        payload = dict(data)
        if kind.startswith("command_") and "who" not in payload:
            payload["who"] = command_who(payload.get("by"), payload.get("source"))
        record = audit_record(self.config.site, self.name, now, kind, message, payload)
        if record is not None:
            log_audit(record)
        # The sink stamps schema, site, loop and sequence number.
        self.sink.publish_event(
            self.name,
            {"time": now, "kind": kind, "severity": severity, "message": message, "data": payload},
        )

    def set_mode(
        self, mode: Mode, reason: str, *, planned: bool = False, who: str | None = None
    ) -> None:
        """Change mode; an automatic change (not requested, not planned) is a WARNING.

        ``who`` asked for it (audit trail): default ``"PLC register"`` for a request,
        ``"gateway"`` for the loop's own decisions.
        """
        old = self.status.mode
        if mode == old:
            return
        self.status.mode = mode
        requested = planned or "request" in reason
        _log.log(
            logging.INFO if requested else logging.WARNING,
            "%s: mode %s -> %s (%s)",
            self.name,
            old.name,
            mode.name,
            reason,
        )
        self.event(
            "mode_change",
            "info" if requested else "warning",
            f"mode {old.name} -> {mode.name}: {reason}",
            {
                "from": old.name,
                "to": mode.name,
                "reason": reason,
                "who": who or ("PLC register" if "request" in reason else "gateway"),
            },
        )
        if mode == Mode.AUTO and self.controller is not None:
            self.controller.begin_bumpless_transfer(self.config.mode.bumpless_cycles)
        if self.test is not None:
            if old == Mode.TEST:
                self.test.left(mode, reason)
            if mode == Mode.TEST:
                self.test.entered()

    def leave_test(self, reason: str, *, who: str = "gateway") -> bool:
        """Leave TEST for MANUAL now (the inputs then return to their values before it).

        Returns
        -------
        bool
            Whether the loop was in TEST.
        """
        if self.status.mode != Mode.TEST:
            return False
        self.modes.mode = Mode.MANUAL
        self.set_mode(Mode.MANUAL, reason, planned=True, who=who)
        self.mode_register.assert_next = True
        return True

    # --------------------------------------------------------------- the loop
    async def run(self, stop: asyncio.Event) -> None:
        """Run cycles until ``stop`` is set, then shut down (hand-back, state, connection)."""
        self.sink.register_loop(
            self.name, self.snapshot, self.commands.receive if self.commands else None
        )
        self.persistence.prepare()
        schedule = PeriodicSchedule(
            self.wall_period, self.clock.now() + self.phase * self.wall_period
        )
        waker = StopWaker(stop, self.clock)
        try:
            with contextlib.suppress(FieldbusError):  # the cycles retry, with backoff
                await self._guarded("connect", self.adapter.connect())
            while not stop.is_set():
                await waker.sleep_until(schedule.deadline)
                if stop.is_set():
                    break
                started = self.clock.now()
                self.status.jitter_ms = 1e3 * schedule.lateness(started)
                try:
                    await self.cycle()
                except BaseException as exc:  # a defect must not kill the service: log, hold
                    if ends_task(exc):
                        raise
                    _log.exception("%s: unexpected error in the cycle", self.name)
                    self.faults.raise_("internal", f"internal error: {exc!r}"[:300])
                    self.modes.mode = Mode.HOLD
                    self.set_mode(Mode.HOLD, "internal error")
                    self._gap = True
                finished = self.clock.now()
                overruns = schedule.overruns
                schedule.advance(finished)
                self.status.last_cycle_on_time = schedule.overruns == overruns
                self.status.overruns, self.status.missed = schedule.overruns, schedule.missed
                if self.on_cycle is not None:
                    try:
                        self.on_cycle(self.status)
                    except BaseException as exc:
                        if ends_task(exc):
                            raise
                        self.faults.raise_("callback", f"cycle callback failed: {exc!r}"[:300])
        finally:
            waker.close()
            await self.shutdown()

    async def _guarded(self, what: str, call: Any) -> Any:
        """Await an adapter call; any exception but a shutdown becomes a FieldbusError."""
        try:
            return await call
        except FieldbusError:
            raise
        except BaseException as exc:
            if ends_task(exc):
                raise
            raise FieldbusError(f"adapter {what} raised {exc!r}"[:300]) from exc

    async def cycle(self) -> None:
        """One cycle; public so tests can drive the loop without a scheduler."""
        t0 = self.clock.now()
        if self.commands is not None:
            self._apply_commands()  # accepted since the last cycle
        st = self.status
        st.cycles += 1
        reading: Reading | None = None
        try:
            reading = await self._guarded("read", self.adapter.read())
            self.faults.clear("comm")
            st.comm_ok = True
        except FieldbusError as exc:
            st.comm_ok = False
            st.last_error = f"read failed: {exc}"
            self.faults.raise_("comm", f"communication lost: {exc}")
        if reading is None:
            self._on_comm_loss()
            st.bad_cycles += 1
            self._publish(t0, None)
            return
        writes: dict[str, float] = {}
        self._handle_ack(reading, writes)
        self._check_speed(reading)
        y, bad = self._validate(reading)
        good = not bad.any()
        self._handle_mode_register(reading, good)
        self.setpoints.read_registers(reading, writes, st.mode != Mode.MONITOR)
        self.limits.read_registers(reading, writes, st.mode != Mode.MONITOR)
        self.publish_setpoints()
        changed, reason = self.modes.observe(inputs_good=good, comm_ok=True)
        if changed:
            self.set_mode(self.modes.mode, reason)
            self.mode_register.assert_next = True
        u = self._act(reading, y, bad, writes)
        self.mode_register.stage(writes, self.plan.mode, st.mode)
        if self.plan.heartbeat is not None:  # alive and communicating, in every mode
            self._heartbeat = (self._heartbeat + 1) % self.config.heartbeat.modulo  # type: ignore[union-attr]
            writes[self.plan.heartbeat] = float(self._heartbeat)
        if writes:
            try:
                await self._guarded("write", self.adapter.write(writes))
                self.faults.clear("write")
                if u is not None:
                    self._u_last = u
                    self._u_recent.append(u)
            except FieldbusError as exc:
                st.last_error = f"write failed: {exc}"
                self.faults.raise_("write", f"write failed: {exc}")
                self._on_comm_loss(counted=False)
            except ValueError as exc:  # InvalidCommandError: nothing was sent
                st.last_error = f"write refused: {exc}"
                self.faults.raise_("write", f"write refused before sending: {exc}")
        if good:
            st.good_cycles += 1
            if not self.faults.active:
                st.last_error = ""  # healthy again: the status line stops showing old news
        else:
            st.bad_cycles += 1
        self._publish(t0, reading)
        self.persistence.maybe_save(st.cycles)

    # ---------------------------------------------------------------- pieces
    def _on_comm_loss(self, *, counted: bool = True) -> None:
        """A read (``counted``: the cycle is not accounted yet) or a write failed."""
        if counted:
            changed, reason = self.modes.observe(inputs_good=False, comm_ok=False)
        else:
            changed, reason = self.modes.write_failed()
        if changed:
            self.set_mode(self.modes.mode, reason)
        self.mode_register.link_lost()
        # the plant's inputs are unknown while the link is down (the PLC may have shed):
        # the histories restart from measured data
        self._gap = True
        self.status.inputs_good = False

    def _check_speed(self, reading: Reading) -> None:
        """Warn (log and event) when the plant's clock disagrees with ``--speed``."""
        if self.plan.plant_time is None:
            return
        sample = reading.get(self.plan.plant_time)
        if sample.quality is not Quality.GOOD:
            return
        message = self._speed_check.feed(reading.finished, sample.value)
        if message is None:
            return
        mismatch = self._speed_check.mismatch
        (_log.warning if mismatch else _log.info)("%s: %s", self.name, message)
        self.event(
            "speed_mismatch" if mismatch else "speed_match",
            "warning" if mismatch else "info",
            message,
            {"speed": self.speed, "plant_speed": self._speed_check.measured},
        )

    def _handle_ack(self, reading: Reading, writes: dict[str, float]) -> None:
        """An HMI acknowledgement: a change of the ack register to a non-zero value."""
        if self.plan.ack is None:
            return
        sample = reading.get(self.plan.ack)
        v = sample.value
        if sample.quality is not Quality.GOOD or not math.isfinite(v):
            return
        if v != 0 and v != self._ack_seen:
            self.acknowledge(None, "ack register")
            writes[self.plan.ack] = 0.0
            v = 0.0
        self._ack_seen = v

    def acknowledge(
        self, output: str | None, source: str, *, who: str | None = None, rid: str | None = None
    ) -> list[str]:
        """Accept latched measurements as they read now (one output, or all).

        Parameters
        ----------
        output : str or None
            One output, or every latched one.
        source : str
            The path: ``"ack register"`` or ``"command"``.
        who : str, optional
            Who asked (audit trail; default: `source`).
        rid : str, optional
            The command's ``id``.

        Returns
        -------
        list of str
            The outputs that were latched.
        """
        latched = dict(self.measurements.latched())
        released = self.measurements.acknowledge(output)
        names = ", ".join(released) or "nothing latched"
        _log.warning("%s: acknowledged by %s: %s", self.name, who or source, names)
        self.event(
            "acknowledged",
            "warning",
            f"latched measurements acknowledged by {source}: {names}",
            {
                "outputs": released,
                "source": source,
                "who": who or source,
                "requested": output,
                "latched": {k: v for k, v in latched.items() if k in released},
                "values": {k: self.status.y.get(k) for k in released},
                "id": rid,
            },
        )
        if released:
            self._gap = True  # the controller restarts from the acknowledged values
        return released

    def _validate(self, reading: Reading) -> tuple[np.ndarray, np.ndarray]:
        """Judge the outputs; return their values and a BAD mask, both ``(r,)``."""
        st = self.status
        t = reading.finished * self.speed  # plant seconds: rate limits are per plant second
        # the model predicts one period ahead: a reading that came much earlier or later
        # (missed slots of an overloaded host) cannot be judged against it
        on_time = (
            self._last_read is not None and abs(t - self._last_read - self._T) <= 0.5 * self._T
        )
        self._last_read = t
        ctrl = None if self._gap or not on_time else self.controller
        checked = self.measurements.check(
            reading,
            t,
            self._applied(reading),
            ctrl.predict_output() if ctrl is not None else None,
            self._coasted + 1,
        )
        y = np.array([c.value for c in checked])
        flags = [c.quality is not Quality.GOOD for c in checked]
        bad_keys: set[str] = set()
        for name, c, flag in zip(self.plan.outputs, checked, flags, strict=True):
            st.y[name] = c.value
            st.quality[name] = c.quality.name
            if flag:
                key = f"signal:{name}"
                bad_keys.add(key)
                self.faults.raise_(key, f"bad measurement: {c.detail or name}")
        if self.faults.active:
            self.faults.clear_prefix("signal:", bad_keys)
        st.latched = self.measurements.latched()
        any_bad = any(flags)
        st.inputs_good = not any_bad
        if any_bad:
            st.last_error = "bad measurement"
        return y, np.array(flags)

    def _handle_mode_register(self, reading: Reading, good: bool) -> None:
        if self.plan.mode is None:
            return
        mode, reason = self.mode_register.observe(
            reading.get(self.plan.mode), self.modes, inputs_good=good
        )
        if mode is not None:
            self.set_mode(mode, reason)

    # --------------------------------------------- operator commands (runtime.commands)
    def _apply_commands(self) -> None:
        """Apply the commands accepted since the last cycle (:mod:`.operator_commands`)."""
        apply_commands(self)

    def publish_setpoints(self) -> None:
        """Status shows the setpoints the controller tracks: clamped into the limits."""
        clamped = self.limits.clamp(self.setpoints.values)
        self.status.ysp = dict(zip(self.plan.outputs, clamped.tolist(), strict=True))

    # ----------------------------------------------------------- control
    def _applied(self, reading: Reading) -> np.ndarray | None:
        """The inputs the plant really has: read-back, else the command registers."""
        u = np.empty(len(self.plan.inputs))
        for j, name in enumerate(self.plan.inputs):
            sample = reading.get(self.plan.applied.get(name, name))
            lo, hi = self._u_ranges[j]
            if sample.quality is not Quality.GOOD or not math.isfinite(sample.value):
                return None
            u[j] = min(max(sample.value, lo), hi)
        return u

    def _ensure_controller(self, y: np.ndarray, u_now: np.ndarray) -> MimoApc:
        if self.controller is None:
            self.controller = self.persistence.warm_start(
                lambda: build_controller(self.config, y, u_now), y, u_now
            )
            self._gap = False
            self._resync = 0 if not self.status.warm_started else self._resync_len()
        elif self._gap:
            self.controller.reset_history(y, u_now)
            self._resync = self._resync_len()
            self._gap = False
        return self.controller

    def _resync_len(self) -> int:
        c = self.config.controller
        return max(c.n, c.m) + (1 if c.offset == "delta" else 0)

    def _coast(self, y: np.ndarray, bad: np.ndarray, u_now: np.ndarray) -> None:
        """A bad cycle: the histories advance on the model's prediction of the bad outputs.

        The inputs are known (read back), so the model keeps simulating the bad outputs
        for as long as they stay bad; when they come back the model check judges them
        against that simulation (with a band growing like the square root of the gap).
        """
        ctrl = self.controller
        if ctrl is None or self._gap:
            self._gap = True
            return
        y_coast = np.where(bad, ctrl.predict_output(), y)
        try:
            ctrl.track(y_coast, u_now, adapt=False)
        except ControlError:
            self._gap = True
            return
        self._coasted = np.where(bad, np.minimum(self._coasted + 1, _COAST_CAP), 0)
        self._resync = self._resync_len()

    def _act(
        self, reading: Reading, y: np.ndarray, bad: np.ndarray, writes: dict[str, float]
    ) -> np.ndarray | None:
        """Compute and stage the commands of this cycle; return what will be applied."""
        mode = self.status.mode
        applied = self._applied(reading)
        u_now = (
            applied
            if applied is not None
            else (self._u_last if self._u_last is not None else self._initial_inputs())
        )
        if not bad.any():
            self._hold_from = None
        elif self._hold_from is None and (since := self.measurements.frozen_since()):
            # the readings of the last `since` cycles were the stuck value: the commands
            # computed from them are not "the last good output"
            back = min(since, len(self._u_recent))
            if back:
                self._hold_from = self._u_recent[-back].copy()
        test = self.test
        if test is not None:
            test.programme.observe(y, u_now, not bad.any())
            if mode == Mode.TEST and bad.any():
                test.hold(
                    "bad measurement: "
                    + ", ".join(
                        n for n, b in zip(self.plan.outputs, bad.tolist(), strict=True) if b
                    )
                )
        if bad.any():  # no step and no adaptation on bad data; the last output is held
            if applied is not None and not self.measurements.any_frozen():
                self._coast(y, bad, u_now)
            else:  # inputs unknown, or histories full of a stuck value: restart them later
                self._gap = True
            if mode == Mode.HOLD:
                u = self._hold_value()
                self._stage(writes, u)
                return u
            return self._restore(writes, u_now)
        if mode == Mode.TEST and test is not None:
            return self._test_step(test, y, u_now, writes)
        if self.config.controller.prior is None:  # no model: nothing to control or track
            if mode == Mode.MONITOR and applied is not None:
                self.status.u = dict(zip(self.plan.inputs, applied.tolist(), strict=True))
            restored = self._restore(writes, u_now)
            if restored is None and mode == Mode.MANUAL:
                self.status.u = dict(zip(self.plan.inputs, u_now.tolist(), strict=True))
            return restored
        ctrl = self._ensure_controller(y, u_now)
        if self.limits.changed:
            ctrl.set_operating_limits(self.limits.low, self.limits.high)
            self.limits.changed = False
        self._coasted[:] = 0
        adapt = self._resync == 0
        self._resync = max(0, self._resync - 1)
        try:
            if mode == Mode.AUTO:
                u = ctrl.step(y, self.setpoints.values, adapt=adapt)
                self._stage(writes, u)
            elif mode == Mode.HOLD:
                u = self._hold_value()
                ctrl.track(y, u, adapt=adapt)
                self._stage(writes, u)
            else:  # MANUAL (the HMI drives the commands) and MONITOR: learn from the plant
                u = u_now
                ctrl.track(y, u, adapt=adapt)
                if mode == Mode.MONITOR:
                    if applied is not None:  # show what the plant has (read-back)
                        self.status.u = dict(zip(self.plan.inputs, applied.tolist(), strict=True))
                    u = None
                restored = self._restore(writes, u_now)
                if restored is not None:
                    u = restored
        except ControlError as exc:  # cannot happen with validated data; never write from it
            self.faults.raise_("controller", f"controller refused the sample: {exc}")
            self._gap = True
            return None
        self.faults.clear("controller")
        for ev in ctrl.drain_events():
            self.event(
                ev.kind,
                "info" if ev.kind == "covariance_reset" else "warning",
                f"{ev.kind.replace('_', ' ')} ({ev.cause})",
                {"cause": ev.cause, "value": ev.value, "sample": ev.sample},
            )
        if u is not None:
            self.status.u = dict(zip(self.plan.inputs, u.tolist(), strict=True))
        return u

    def _test_step(
        self, test: TestMode, y: np.ndarray, u_now: np.ndarray, writes: dict[str, float]
    ) -> np.ndarray | None:
        """A good cycle in TEST: the programme's inputs, guarded; its end goes to MANUAL."""
        test.resumed()
        if self.controller is not None or self.config.controller.prior is not None:
            ctrl = self._ensure_controller(y, u_now)
            try:  # keeps the model check's prediction in step with the plant
                ctrl.track(y, u_now, adapt=False)
            except ControlError:
                self._gap = True
        cmd = test.programme.step(y, u_now)
        if cmd.done is not None:
            self.modes.mode = Mode.MANUAL
            self.set_mode(Mode.MANUAL, cmd.done)
            self.mode_register.assert_next = True
            return self._restore(writes, u_now)
        u = test.guard(cmd.u, self._u_last if self._u_last is not None else u_now)
        self._stage(writes, u)
        self.status.u = dict(zip(self.plan.inputs, u.tolist(), strict=True))
        return u

    def _restore(self, writes: dict[str, float], u_now: np.ndarray) -> np.ndarray | None:
        """After a step test: the next step back to the inputs before it (MANUAL, MONITOR)."""
        if self.test is None or self.status.mode not in (Mode.MANUAL, Mode.MONITOR):
            return None
        u = self.test.restore_step(self._u_last if self._u_last is not None else u_now)
        if u is not None:
            self._stage(writes, u)
            self.status.u = dict(zip(self.plan.inputs, u.tolist(), strict=True))
        return u

    def _stage(self, writes: dict[str, float], u: np.ndarray) -> None:
        for name, value in zip(self.plan.inputs, u.tolist(), strict=True):
            writes[name] = value

    def _hold_value(self) -> np.ndarray:
        """The HOLD output, approached from the last written one at the inputs' rate limits."""
        if self.config.mode.hold_output == "last" and self._hold_from is not None:
            target = self._hold_from  # from before a frozen sensor's stuck readings
        elif self.config.mode.hold_output == "last" and self._u_last is not None:
            return self._u_last.copy()
        else:
            target = self._safe
        if self._u_last is None:
            return target.copy()
        step = self._rate_steps
        return np.clip(target, self._u_last - step, self._u_last + step)

    def _initial_inputs(self) -> np.ndarray:
        return np.array(
            [i.initial if i.initial is not None else i.safe for i in self.config.inputs]
        )

    # ------------------------------------------------------------- telemetry
    def _publish(self, t0: float, reading: Reading | None) -> None:
        self.status.latency_ms = 1e3 * (self.clock.now() - t0)
        self.sink.publish_telemetry(self.name, telemetry_record(self, reading is not None))

    def snapshot(self) -> dict[str, Any]:
        """Current state and model (the answer of the state query)."""
        return snapshot(self)

    # -------------------------------------------------------------- shutdown
    async def shutdown(self) -> None:
        """Hand the loop back to the PLC, persist the state, close the connection.

        The mode register gets the ``mode.on_stop`` code (MANUAL by default: the PLC and
        its operator own the outputs, which keep their last values); inputs with a
        ``shutdown`` value get it only if the gateway was driving them (AUTO or HOLD).
        """
        writes: dict[str, float] = {}
        if self.status.mode in (Mode.AUTO, Mode.HOLD):
            writes.update(
                {i.name: i.shutdown for i in self.config.inputs if i.shutdown is not None}
            )
        if self.test is not None:  # a step test: one step back towards the inputs before it
            if self.status.mode == Mode.TEST:
                self.test.left(Mode.MANUAL, "gateway stopping")
            u = self.test.restore_step(self._u_last)
            if u is not None:
                self._stage(writes, u)
        on_stop = self.config.mode.on_stop
        if self.plan.mode is not None and on_stop != "keep":
            writes[self.plan.mode] = float(self.mode_register.codes[Mode[on_stop]])
        if writes and self.adapter.connected:
            try:
                await self._guarded("write", self.adapter.write(writes))
                if on_stop != "keep":
                    self.set_mode(Mode[on_stop], "gateway stopping: loop handed back", planned=True)
                _log.info("%s: stop: wrote %s", self.name, _describe(writes, self.plan.mode))
            except (FieldbusError, ValueError) as exc:
                _log.error("%s: stop: could not hand the loop back: %s", self.name, exc)
        await self.persistence.final_save()
        with contextlib.suppress(FieldbusError):
            await self._guarded("close", self.adapter.close())
        self.sink.unregister_loop(self.name)


def _describe(writes: Mapping[str, float], mode_signal: str | None) -> str:
    parts = [f"{'mode' if k == mode_signal else k} = {v:g}" for k, v in writes.items()]
    return ", ".join(parts)
