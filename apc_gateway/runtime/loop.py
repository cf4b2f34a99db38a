"""The control loop: read -> validate -> decide mode -> step/track -> write -> publish.

One :class:`ControlLoop` owns one loop file's cycle. It schedules against absolute
deadlines, sees only the fieldbus and telemetry interfaces, and never lets a fault escape:
communication loss, bad data and refused writes become quality flags, mode changes and
events. Faults are logged on the edge: once when they start, once on recovery.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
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

from .clock import Clock, MonotonicClock
from .commands import CommandInbox, ModeCommand, SetpointCommand, SetpointOverrides
from .controller_factory import build_controller
from .modes import Mode, ModeMachine
from .persistence import load_state, remove_stale_temp_files, save_state
from .plan import SignalPlan
from .schedule import PeriodicSchedule
from .validation import MeasurementCheck, SignalValidator

__all__ = ["ControlLoop", "LoopStatus"]

_log = logging.getLogger(__name__)


@dataclass
class LoopStatus:
    """What the loop did last (read by telemetry, the state query and the watchdog)."""

    mode: Mode = Mode.MONITOR
    cycles: int = 0
    good_cycles: int = 0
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


class _Faults:
    """Edge-triggered fault bookkeeping: log and emit once on start and once on clear."""

    def __init__(self, loop: ControlLoop) -> None:
        self._loop = loop
        self.active: dict[str, tuple[str, float]] = {}

    def raise_(self, key: str, message: str) -> None:
        if key in self.active:
            _log.debug("%s: %s (still)", self._loop.name, message)
            self.active[key] = (message, self.active[key][1])
            return
        self.active[key] = (message, self._loop.clock.now())
        _log.error("%s: %s", self._loop.name, message)
        self._loop.event("fault", "error", message, {"fault": key})

    def clear(self, key: str) -> None:
        entry = self.active.pop(key, None)
        if entry is None:
            return
        message, since = entry
        took = self._loop.clock.now() - since
        text = f"recovered from: {message} (after {took:.2f} s)"
        _log.info("%s: %s", self._loop.name, text)
        self._loop.event("recovery", "info", text, {"fault": key, "duration_s": took})

    def clear_prefix(self, prefix: str, keep: set[str]) -> None:
        for key in [k for k in self.active if k.startswith(prefix) and k not in keep]:
            self.clear(key)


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
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.config = config
        self.name = config.name
        self.adapter = adapter
        self.sink = sink or NullSink()
        self.clock = clock or MonotonicClock()
        self.speed = float(speed)
        self.wall_period = config.period_s / self.speed
        self.plan = SignalPlan.from_config(config)
        if state_path is None and config.persistence.path is not None:
            state_path = Path(config.persistence.path)
        self.state_path = state_path
        if not 0.0 <= phase < 1.0:
            raise ValueError(f"phase must be in [0, 1), got {phase!r}")
        self.phase = phase
        self.on_cycle = on_cycle
        self.status = LoopStatus(mode=Mode[config.mode.initial])
        self.modes = ModeMachine(Mode[config.mode.initial], config.mode.bad_cycles_to_hold)
        self.faults = _Faults(self)
        self.controller: MimoApc | None = None
        self._codes = {Mode[k]: v for k, v in config.mode.codes.items()}
        self._modes_by_code = {v: k for k, v in self._codes.items()}
        self._validators = [
            SignalValidator(
                o.name, MeasurementCheck(o.range[0], o.range[1], o.max_rate, o.frozen_cycles)
            )
            for o in config.outputs
        ]
        self._setpoints = np.array([o.setpoint_default for o in config.outputs])
        self._sp_ranges = [o.setpoint_range or o.range for o in config.outputs]
        self._u_ranges = [i.range for i in config.inputs]
        self._u_last: np.ndarray | None = None  # last input the plant was given by us
        self._safe = np.array([i.safe for i in config.inputs])
        self._heartbeat = 0
        self._mode_register: int | None = None  # last value seen in / written to the PLC
        self._assert_mode = True  # write our mode into the PLC register at the next chance
        self._resync = 0
        self._gap = True
        self._save_task: asyncio.Task[None] | None = None
        self._stop_requested = False
        # operator commands over telemetry (runtime.commands); None: nothing subscribes
        self.commands: CommandInbox | None = (
            CommandInbox.for_loop(config, self.event) if config.telemetry.commands.enabled else None
        )
        self._sp_overrides = SetpointOverrides()

    # ------------------------------------------------------------------ events
    def event(self, kind: str, severity: str, message: str, data: Mapping[str, Any]) -> None:
        """Publish one event on the loop's event channel (never blocks)."""
        # The sink stamps schema, site, loop and sequence number.
        self.sink.publish_event(
            self.name,
            {
                "time": self.clock.wall(),
                "kind": kind,
                "severity": severity,
                "message": message,
                "data": dict(data),
            },
        )

    def _set_mode(self, mode: Mode, reason: str) -> None:
        old = self.status.mode
        if mode == old:
            return
        self.status.mode = mode
        _log.info("%s: mode %s -> %s (%s)", self.name, old.name, mode.name, reason)
        self.event(
            "mode_change",
            "info" if "request" in reason else "warning",
            f"mode {old.name} -> {mode.name}: {reason}",
            {"from": old.name, "to": mode.name, "reason": reason},
        )
        if mode == Mode.AUTO and self.controller is not None:
            self.controller.begin_bumpless_transfer(self.config.mode.bumpless_cycles)

    # --------------------------------------------------------------- the loop
    async def run(self, stop: asyncio.Event) -> None:
        """Run cycles until ``stop`` is set, then shut down (outputs, state, connection)."""
        self.sink.register_loop(
            self.name, self.snapshot, self.commands.receive if self.commands else None
        )
        schedule = PeriodicSchedule(
            self.wall_period, self.clock.now() + self.phase * self.wall_period
        )
        try:
            with contextlib.suppress(FieldbusError):
                await self.adapter.connect()
            while not stop.is_set():
                await self.clock.sleep_until(schedule.deadline, stop)
                if stop.is_set():
                    break
                started = self.clock.now()
                self.status.jitter_ms = 1e3 * schedule.lateness(started)
                try:
                    await self.cycle()
                except Exception as exc:  # a defect must not kill the service: log, hold
                    _log.exception("%s: unexpected error in the cycle", self.name)
                    self.faults.raise_("internal", f"internal error: {exc!r}")
                    self.modes.mode = Mode.HOLD
                    self._set_mode(Mode.HOLD, "internal error")
                finished = self.clock.now()
                overruns = schedule.overruns
                schedule.advance(finished)
                self.status.last_cycle_on_time = schedule.overruns == overruns
                self.status.overruns, self.status.missed = schedule.overruns, schedule.missed
                if self.on_cycle is not None:
                    self.on_cycle(self.status)
        finally:
            await self.shutdown()

    async def cycle(self) -> None:
        """One cycle; public so tests can drive the loop without a scheduler."""
        t0 = self.clock.now()
        if self.commands is not None:
            self._apply_commands()  # accepted since the last cycle
        st = self.status
        st.cycles += 1
        reading: Reading | None = None
        try:
            reading = await self.adapter.read()
            self.faults.clear("comm")
            st.comm_ok = True
        except FieldbusError as exc:
            st.comm_ok = False
            st.last_error = f"read failed: {exc}"
            self.faults.raise_("comm", f"communication lost: {exc}")
        if reading is None:
            self._on_comm_loss()
            self._publish(t0, None)
            return
        y, good = self._validate(reading)
        writes: dict[str, float] = {}
        self._handle_mode_register(reading, good, writes)
        self._read_setpoints(reading, writes)
        changed, reason = self.modes.observe(inputs_good=good, comm_ok=True)
        if changed:
            self._set_mode(self.modes.mode, reason)
            self._assert_mode = True
        u = self._act(reading, y, good, writes)
        if self._assert_mode and self.plan.mode is not None:
            writes[self.plan.mode] = float(self._codes[st.mode])
            self._mode_register = self._codes[st.mode]
            self._assert_mode = False
        if good and self.plan.heartbeat is not None:
            self._heartbeat = (self._heartbeat + 1) % self.config.heartbeat.modulo  # type: ignore[union-attr]
            writes[self.plan.heartbeat] = float(self._heartbeat)
        if writes:
            try:
                await self.adapter.write(writes)
                self.faults.clear("write")
                if u is not None:
                    self._u_last = u
            except FieldbusError as exc:
                st.last_error = f"write failed: {exc}"
                self.faults.raise_("write", f"write failed: {exc}")
                self._on_comm_loss()
        if good:
            st.good_cycles += 1
            if not self.faults.active:
                st.last_error = ""  # healthy again: the status line stops showing old news
        self._publish(t0, reading)
        self._maybe_persist()

    # ---------------------------------------------------------------- pieces
    def _on_comm_loss(self) -> None:
        changed, reason = self.modes.observe(inputs_good=False, comm_ok=False)
        if changed:
            self._set_mode(self.modes.mode, reason)
        self._assert_mode = True  # a restarted PLC has lost our mode: write it back
        self._gap = True
        self.status.inputs_good = False

    def _validate(self, reading: Reading) -> tuple[np.ndarray, bool]:
        st = self.status
        y = np.empty(len(self.plan.outputs))
        good = True
        bad_keys: set[str] = set()
        for i, (name, validator) in enumerate(
            zip(self.plan.outputs, self._validators, strict=True)
        ):
            # rate limits are in plant units per plant second
            checked = validator.validate(reading.values[name], reading.finished * self.speed)
            y[i] = checked.value
            st.y[name] = checked.value
            st.quality[name] = checked.quality.name
            if checked.quality is not Quality.GOOD:
                good = False
                key = f"signal:{name}"
                bad_keys.add(key)
                self.faults.raise_(key, f"bad measurement: {checked.detail or name}")
        self.faults.clear_prefix("signal:", bad_keys)
        st.inputs_good = good
        if not good:
            st.last_error = "bad measurement"
        return y, good

    def _handle_mode_register(self, reading: Reading, good: bool, writes: dict[str, float]) -> None:
        if self.plan.mode is None:
            return
        sample = reading.values[self.plan.mode]
        value = sample.value
        code = int(value) if sample.quality is Quality.GOOD and math.isfinite(value) else None
        if code is not None and code != value:
            code = None
        if self._assert_mode or self._mode_register is None:
            return  # our own mode goes into the register this cycle (start, reconnection)
        if code == self._mode_register:
            return
        requested = self._modes_by_code.get(code) if code is not None else None
        if requested is None:
            self.event(
                "mode_request_refused",
                "warning",
                f"mode register holds {value!r}, not a known mode code",
                {"value": value},
            )
            self._assert_mode = True
            return
        changed, reason = self.modes.request(requested, inputs_good=good)
        self._mode_register = code
        if changed:
            self._set_mode(requested, "operator request")
        elif requested != self.status.mode:
            self.event("mode_request_refused", "warning", reason, {"requested": requested.name})
            self._assert_mode = True  # show the operator the mode we are really in

    def _read_setpoints(self, reading: Reading, writes: dict[str, float]) -> None:
        for i, name in enumerate(self.plan.outputs):
            sig = self.plan.setpoints.get(name)
            if sig is None:
                continue
            sample = reading.values[sig]
            lo, hi = self._sp_ranges[i]
            v = sample.value
            key = f"setpoint:{name}"
            if sample.quality is Quality.GOOD and math.isfinite(v) and lo <= v <= hi:
                # a command's setpoint holds until the register changes (runtime.commands)
                if self._sp_overrides.register_in_charge(name, v) and v != self._setpoints[i]:
                    self._setpoints[i] = v
                self.faults.clear(key)
            else:
                if key not in self.faults.active:
                    self.event(
                        "setpoint_refused",
                        "warning",
                        f"setpoint {name} = {v!r} refused (range [{lo}, {hi}]); "
                        f"keeping {self._setpoints[i]:g}",
                        {"output": name, "value": v},
                    )
                self.faults.active.setdefault(key, (f"setpoint {name} refused", self.clock.now()))
                if self.status.mode != Mode.MONITOR:
                    writes[sig] = float(self._setpoints[i])  # show the active setpoint
        self.status.ysp = dict(zip(self.plan.outputs, self._setpoints.tolist(), strict=True))

    # --------------------------------------------- operator commands (runtime.commands)
    def _apply_commands(self) -> None:
        """Apply the commands accepted since the last cycle, oldest first."""
        assert self.commands is not None
        for accepted in self.commands.drain():
            cmd = accepted.command
            if isinstance(cmd, ModeCommand):  # the PLC mode register's path
                changed, reason = self.modes.request(cmd.mode, inputs_good=self.status.inputs_good)
                if changed:
                    self._set_mode(cmd.mode, "operator request (command)")
                    self._assert_mode = True  # show the new mode in the PLC's mode register
                    self.commands.applied(accepted, f"mode is {cmd.mode.name}")
                elif cmd.mode == self.status.mode:
                    self.commands.applied(accepted, reason)
                else:
                    self.commands.not_applied(accepted, reason)
            elif isinstance(cmd, SetpointCommand):
                old = float(self._setpoints[cmd.index])
                self._setpoints[cmd.index] = cmd.value
                self._sp_overrides.hold(cmd.output)
                self.status.ysp[cmd.output] = cmd.value
                self.commands.applied(
                    accepted,
                    f"setpoint {cmd.output} {old:g} -> {cmd.value:g} "
                    "(until its PLC register changes)",
                )
            elif self.controller is None:
                self.commands.not_applied(
                    accepted, "no controller yet (it starts from the initial covariance)"
                )
            else:
                self.controller.request_covariance_reset()
                self.commands.applied(accepted, "covariance reset requested")

    def _applied(self, reading: Reading) -> np.ndarray | None:
        """The inputs the plant really has: read-back, else the command registers."""
        u = np.empty(len(self.plan.inputs))
        for j, name in enumerate(self.plan.inputs):
            sample = reading.values[self.plan.applied.get(name, name)]
            lo, hi = self._u_ranges[j]
            if sample.quality is not Quality.GOOD or not math.isfinite(sample.value):
                return None
            u[j] = min(max(sample.value, lo), hi)
        return u

    def _ensure_controller(self, y: np.ndarray, u_now: np.ndarray) -> MimoApc:
        if self.controller is None:
            self.controller = build_controller(self.config, y, u_now)
            self._warm_start(y, u_now)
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

    def _act(
        self, reading: Reading, y: np.ndarray, good: bool, writes: dict[str, float]
    ) -> np.ndarray | None:
        """Compute and stage the commands of this cycle; return what will be applied."""
        mode = self.status.mode
        applied = self._applied(reading)
        u_now = (
            applied
            if applied is not None
            else (self._u_last if self._u_last is not None else self._initial_inputs())
        )
        if not good:
            self._gap = True  # bad data: no step, no track, adaptation paused
            if mode == Mode.HOLD:
                u = self._hold_value()
                self._stage(writes, u)
                return u
            return None
        ctrl = self._ensure_controller(y, u_now)
        adapt = self._resync == 0
        self._resync = max(0, self._resync - 1)
        try:
            if mode == Mode.AUTO:
                u = ctrl.step(y, self._setpoints, adapt=adapt)
                self._stage(writes, u)
            elif mode == Mode.HOLD:
                u = self._hold_value()
                ctrl.track(y, u, adapt=adapt)
                self._stage(writes, u)
            else:  # MANUAL (the HMI drives the commands) and MONITOR: learn from the plant
                u = u_now
                ctrl.track(y, u, adapt=adapt)
                u = None if mode == Mode.MONITOR else u
        except ControlError as exc:  # cannot happen with validated data; never write from it
            self.faults.raise_("controller", f"controller refused the sample: {exc}")
            self._gap = True
            return None
        self.faults.clear("controller")
        for ev in ctrl.drain_events():
            if ev.kind == "covariance_reset":
                self.event(
                    "covariance_reset",
                    "info",
                    f"covariance reset ({ev.cause})",
                    {"cause": ev.cause, "value": ev.value, "sample": ev.sample},
                )
            else:
                self.event(
                    ev.kind,
                    "warning",
                    f"{ev.kind} ({ev.cause})",
                    {"cause": ev.cause, "value": ev.value, "sample": ev.sample},
                )
        if u is not None:
            self.status.u = dict(zip(self.plan.inputs, u.tolist(), strict=True))
        return u

    def _stage(self, writes: dict[str, float], u: np.ndarray) -> None:
        for name, value in zip(self.plan.inputs, u.tolist(), strict=True):
            writes[name] = value

    def _hold_value(self) -> np.ndarray:
        if self.config.mode.hold_output == "last" and self._u_last is not None:
            return self._u_last.copy()
        return self._safe.copy()

    def _initial_inputs(self) -> np.ndarray:
        return np.array(
            [i.initial if i.initial is not None else i.safe for i in self.config.inputs]
        )

    # ------------------------------------------------------------- telemetry
    def _publish(self, t0: float, reading: Reading | None) -> None:
        st = self.status
        st.latency_ms = 1e3 * (self.clock.now() - t0)
        diag = self.controller.diagnostics if self.controller is not None else None
        record = {  # the cycle part of an apc-gateway/telemetry/1 record
            "time": self.clock.wall(),
            "cycle": st.cycles,
            "mode": st.mode.name,
            "y": {k: _num(v) for k, v in st.y.items()},
            "ysp": {k: _num(v) for k, v in st.ysp.items()},
            "u": {k: _num(v) for k, v in st.u.items()},
            "quality": dict(st.quality)
            if reading is not None
            else {k: "BAD" for k in self.plan.outputs},
            "prediction_error": (
                dict(zip(self.plan.outputs, (_num(v) for v in diag.prediction_error), strict=True))
                if diag
                else {}
            ),
            "trace_p": _num(diag.trace_p) if diag else None,
            "resets": diag.resets if diag else 0,
            "latency_ms": st.latency_ms,
            "overruns": st.overruns,
        }
        self.sink.publish_telemetry(self.name, record)

    def snapshot(self) -> dict[str, Any]:
        """Current state and model (the answer of the state query)."""
        st = self.status
        out: dict[str, Any] = {
            "loop": self.name,
            "site": self.config.site,
            "mode": st.mode.name,
            "cycles": st.cycles,
            "good_cycles": st.good_cycles,
            "comm_ok": st.comm_ok,
            "overruns": st.overruns,
            "missed": st.missed,
            "jitter_ms": st.jitter_ms,
            "latency_ms": st.latency_ms,
            "telemetry_dropped": self.sink.dropped,
            "last_error": st.last_error,
            "faults": {k: v[0] for k, v in self.faults.active.items()},
            "y": dict(st.y),
            "ysp": dict(st.ysp),
            "u": dict(st.u),
        }
        if self.controller is not None:
            model = self.controller.model
            out["diagnostics"] = self.controller.diagnostics.as_dict()
            out["model"] = {
                "A": model.A.tolist(),
                "B": model.B.tolist(),
                "offset": self.controller.offset,
            }
        return out

    # ----------------------------------------------------------- persistence
    def _state_doc(self) -> dict[str, Any] | None:
        if self.controller is None:
            return None
        return {
            "controller": dict(self.controller.state()),
            "mode": self.status.mode.name,
            "saved_at": time.time(),
        }

    def _maybe_persist(self) -> None:
        every = self.config.persistence.every_cycles
        if self.state_path is None or self.status.cycles % every:
            return
        if self._save_task is not None and not self._save_task.done():
            return  # the previous save is still running: skip, never queue up
        doc = self._state_doc()
        if doc is None:
            return
        self._save_task = asyncio.get_running_loop().create_task(self._save(doc))

    async def _save(self, doc: dict[str, Any]) -> None:
        assert self.state_path is not None
        try:
            await asyncio.to_thread(save_state, self.state_path, self.name, doc)
            self.faults.clear("persist")
        except Exception as exc:  # OSError, StateFileError, a defect: a fault, never silent
            self.faults.raise_("persist", f"cannot save state to {self.state_path}: {exc}")

    def _warm_start(self, y: np.ndarray, u_now: np.ndarray) -> None:
        if self.state_path is None or self.controller is None:
            return
        for stale in remove_stale_temp_files(self.state_path):
            _log.info("%s: removed %s (left by a save that did not finish)", self.name, stale)
        try:
            doc = load_state(self.state_path, self.name)
            self.controller.restore(doc.get("controller"))
        except FileNotFoundError:
            _log.info("%s: no saved state at %s: cold start", self.name, self.state_path)
            return
        except Exception as exc:  # StateFileError, StateError; a defect: no half-restored state
            _log.warning("%s: ignoring saved state (%s): cold start", self.name, exc)
            self.event("state_ignored", "warning", f"saved state ignored: {exc}", {})
            self.controller = build_controller(self.config, y, u_now)
            return
        self.controller.reset_history(y, u_now)
        self.status.warm_started = True
        _log.info("%s: warm start from %s", self.name, self.state_path)
        self.event("warm_start", "info", f"warm start from {self.state_path}", {})

    # -------------------------------------------------------------- shutdown
    async def shutdown(self) -> None:
        """Write the shutdown outputs (unless in MONITOR), persist, close the connection."""
        shutdown = {i.name: i.shutdown for i in self.config.inputs if i.shutdown is not None}
        if shutdown and self.status.mode != Mode.MONITOR and self.adapter.connected:
            try:
                await self.adapter.write(shutdown)
                _log.info("%s: shutdown outputs written", self.name)
            except FieldbusError as exc:
                _log.error("%s: could not write the shutdown outputs: %s", self.name, exc)
        if self._save_task is not None:
            with contextlib.suppress(Exception):
                await self._save_task
        doc = self._state_doc()
        if doc is not None and self.state_path is not None:
            try:
                await asyncio.to_thread(save_state, self.state_path, self.name, doc)
            except Exception as exc:  # OSError, StateFileError: logged, the stop goes on
                _log.error("%s: cannot save state to %s: %s", self.name, self.state_path, exc)
        with contextlib.suppress(FieldbusError):
            await self.adapter.close()
        self.sink.unregister_loop(self.name)


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None
