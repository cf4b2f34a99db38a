"""The protocol-agnostic core of an emulator: model, clock, heartbeat logic and faults.

One `PlantRunner` is shared by every protocol server of an emulator. It

- advances the plant in real time times a speed factor, in steps of exactly the plant's
  integration step (plant time is always ``steps * step``), against absolute deadlines
  ``t0 + n * step / speed`` on an injectable monotonic clock. A late tick catches up by
  stepping the model without sleeping, at most ``max_catchup_steps`` per tick; beyond
  that the time base slips (plant time falls behind the wall clock), the slipped steps
  are counted and the ``lagging`` status bit latches. Ticks that found more than one step
  due count as overruns. Clients polling the servers never advance the plant.
- holds the writable signals (commands, setpoints, mode request, heartbeat) and
  validates every write against the signal map, atomically for a group of writes.
- runs the PLC-style heartbeat watchdog (docs/plc-interface.md): once the heartbeat has
  been written the first time, the watchdog is armed; the gateway's commands are taken
  only while the heartbeat changes within ``heartbeat_timeout`` wall seconds *and* the
  mode register says the gateway drives the outputs (AUTO, HOLD or TEST). A stale
  heartbeat in AUTO, HOLD or TEST applies the safe output and sets ``fallback_active``,
  until the heartbeat changes again or the mode register hands the outputs to the HMI
  (MONITOR, MANUAL).
- applies the injected faults (`faults.FaultSet`) to the published values and tells the
  servers which communication faults are in force.

Timing is driven either by `run` (asyncio) or, in unit tests, by calling `tick` with
explicit clock readings: nothing in here sleeps.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from .faults import (
    SENSOR_KINDS,
    CommFaults,
    Fault,
    FaultKind,
    FaultSet,
    FaultSpecError,
    parse_fault,
)
from .plants import Plant
from .signal_map import (
    DataType,
    Mode,
    ReadOnlySignalError,
    Role,
    SignalMap,
    SignalValueError,
    StatusBit,
)

__all__ = ["Clock", "PlantRunner"]

_log = logging.getLogger(__name__)

Clock = Callable[[], float]
"""A monotonic clock returning seconds (``time.monotonic`` by default)."""


def _finite(name: str, x: object, *, lo: float = 0.0, lo_open: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {x!r}")
    if x < lo or (lo_open and x == lo):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo:g}, got {x!r}")
    return float(x)


class PlantRunner:
    """Runs one plant in (scaled) real time and serves its signals.

    Parameters
    ----------
    plant : Plant
        The model adapter (`plants.make_plant`).
    speed : float, optional
        Plant seconds per wall second (> 0). ``20`` runs the plant 20 times faster than
        real time.
    heartbeat_timeout : float, optional
        Wall seconds without a heartbeat change before the safe output is applied;
        ``0`` disables the watchdog.
    safe_output : sequence of float or mapping, optional
        Commands applied in fallback, shape ``(s,)`` or ``{name: value}`` (missing names
        take the plant default: pumps off for the tank, zero commands for the drone).
    noise_std : float, optional
        Standard deviation of gaussian sensor noise added to every measurement each
        step, in the measurement's unit.
    seed : int, optional
        Seed of the noise generator.
    clock : callable, optional
        Monotonic wall clock in seconds; inject a fake one in tests.
    max_catchup_steps : int, optional
        Most steps one late tick may run without sleeping before the time base slips.
    faults : iterable of str or Fault, optional
        Faults active from the start.

    Raises
    ------
    ValueError
        A parameter out of range (`signal_map.SignalValueError` for a bad safe output,
        `faults.FaultSpecError` for a bad fault).
    """

    max_idle = 0.05
    """Longest sleep of `run` between ticks, s: bounds the watchdog and fault latency."""

    def __init__(
        self,
        plant: Plant,
        *,
        speed: float = 1.0,
        heartbeat_timeout: float = 2.0,
        safe_output: Sequence[float] | Mapping[str, float] | np.ndarray | None = None,
        noise_std: float = 0.0,
        seed: int | None = None,
        clock: Clock = time.monotonic,
        max_catchup_steps: int = 100,
        faults: Iterable[str | Fault] = (),
    ) -> None:
        self.plant = plant
        self.signal_map: SignalMap = plant.signal_map
        self.speed = _finite("speed", speed, lo_open=True)
        self.heartbeat_timeout = _finite("heartbeat_timeout", heartbeat_timeout)
        self.noise_std = _finite("noise_std", noise_std)
        if not isinstance(max_catchup_steps, int) or max_catchup_steps < 1:
            raise ValueError(f"max_catchup_steps must be an int >= 1, got {max_catchup_steps!r}")
        self.max_catchup_steps = max_catchup_steps
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._commands = plant.command_names
        self._measured = plant.measurement_names + plant.diagnostic_names
        self.safe_output = self._resolve_safe_output(safe_output)

        sm = self.signal_map
        self._values: dict[str, float | int | bool] = {}
        for role in (Role.MODE_REQUEST, Role.HEARTBEAT, Role.ALARM_RESET, Role.ACKNOWLEDGE):
            for sig in sm.by_role(role):
                self._values[sig.name] = False if sig.dtype is DataType.BOOL else 0
        for name, x in zip(self._commands, plant.initial_commands(), strict=True):
            self._values[name] = float(x)
        for sig, x in zip(sm.by_role(Role.SETPOINT), plant.initial_setpoints(), strict=True):
            self._values[sig.name] = float(sig.validate(float(x)))
        self._applied = np.array([self._values[n] for n in self._commands], dtype=float)

        self._faults = FaultSet()
        self._frozen: dict[str, float] = {}
        self._noise: dict[str, float] = dict.fromkeys(self._measured, 0.0)
        self._published: dict[str, float] = {}
        self._drop_listeners: list[Callable[[], None]] = []

        self._t0: float | None = None
        self._started_at: float | None = None
        self._steps = 0
        self.overruns = 0
        """Ticks that found more than one step due (a deadline was missed)."""
        self.slipped_steps = 0
        """Steps given up because the loop was too far behind (plant time slipped)."""
        self._lagging = False
        self._lag_logged = False

        self._hb_armed = False
        self._hb_last_change = 0.0
        self._fallback = False
        self._alarm_latched = False

        self._publish()
        for f in faults:
            self.inject(f)

    # ------------------------------------------------------------------ config
    def _resolve_safe_output(
        self, safe: Sequence[float] | Mapping[str, float] | np.ndarray | None
    ) -> np.ndarray:
        out = self.plant.default_safe_output().astype(float)
        if safe is None:
            return out
        if isinstance(safe, Mapping):
            for name, x in safe.items():
                if name not in self._commands:
                    raise SignalValueError(
                        f"safe output: {name!r} is not a command (commands: "
                        f"{', '.join(self._commands)})"
                    )
                out[self._commands.index(name)] = self.signal_map[name].validate(x)
            return out
        vals = list(safe)
        if len(vals) != len(self._commands):
            raise SignalValueError(
                f"safe output needs {len(self._commands)} values ({', '.join(self._commands)}),"
                f" got {len(vals)}"
            )
        return np.array(
            [self.signal_map[n].validate(x) for n, x in zip(self._commands, vals, strict=True)],
            dtype=float,
        )

    @property
    def step_wall(self) -> float:
        """Wall seconds per plant step, ``step / speed``."""
        return self.plant.step / self.speed

    # --------------------------------------------------------------- scheduler
    def now(self) -> float:
        """Read the runner's wall clock."""
        return self._clock()

    def start(self, now: float | None = None) -> None:
        """Set the time base: the next step is due one ``step / speed`` after ``now``."""
        now = self._clock() if now is None else now
        self._t0 = now - self._steps * self.step_wall
        self._started_at = now
        _log.info(
            "%s running at speed %g: step %g s plant time every %.4g s wall",
            self.plant.name,
            self.speed,
            self.plant.step,
            self.step_wall,
        )

    @property
    def started(self) -> bool:
        """True once `start` (or the first `tick`) set the time base."""
        return self._t0 is not None

    def tick(self, now: float | None = None) -> float:
        """Run every step due at wall time ``now`` and the watchdog; return the next deadline.

        Parameters
        ----------
        now : float, optional
            Clock reading, s (default: read the clock).

        Returns
        -------
        float
            Wall time at which the next step is due.
        """
        now = self._clock() if now is None else now
        if self._t0 is None:
            self.start(now)
        assert self._t0 is not None
        changed = bool(self._faults.expire(now))
        self._check_heartbeat(now)
        sw = self.step_wall
        due = math.floor((now - self._t0) / sw + 1e-9) - self._steps
        if due > 1:
            self.overruns += 1
        if due > self.max_catchup_steps:
            slip = due - self.max_catchup_steps
            self._t0 += slip * sw
            self.slipped_steps += slip
            self._lagging = True
            if not self._lag_logged:
                _log.error(
                    "%s scheduler %d steps behind: plant time slips (speed %g too high?)",
                    self.plant.name,
                    due,
                    self.speed,
                )
                self._lag_logged = True
            else:
                _log.debug("scheduler slipped %d more steps", slip)
            due = self.max_catchup_steps
        for _ in range(max(due, 0)):
            self._step_once()
        if due > 0 or changed:
            self._publish(new_noise=due > 0)
        return self._t0 + (self._steps + 1) * sw

    async def run(self) -> None:
        """Advance the plant in real time until cancelled."""
        if self._t0 is None:
            self.start()
        while True:
            deadline = self.tick()
            delay = min(deadline - self._clock(), self.max_idle)
            await asyncio.sleep(max(delay, 0.0))

    def _step_once(self) -> None:
        if self._fallback:
            u = self.safe_output
        else:
            u = np.array([self._values[n] for n in self._commands], dtype=float)
        self.plant.advance(u)
        self._applied = u.copy()
        self._steps += 1
        if self.plant.overflow().any() and not self._alarm_latched:
            self._alarm_latched = True
            _log.error("%s: tank overflow", self.plant.name)

    # ------------------------------------------------------------------ values
    @property
    def steps(self) -> int:
        """Plant steps taken since start."""
        return self._steps

    @property
    def plant_time(self) -> float:
        """Plant time in s, exactly ``steps * step``."""
        return self._steps * self.plant.step

    @property
    def wall_elapsed(self) -> float:
        """Wall seconds since `start` (0 before)."""
        return 0.0 if self._started_at is None else self._clock() - self._started_at

    @property
    def fallback_active(self) -> bool:
        """True while the safe output replaces the commands."""
        return self._fallback

    @property
    def heartbeat_armed(self) -> bool:
        """True once the heartbeat was written."""
        return self._hb_armed

    @property
    def applied(self) -> np.ndarray:
        """Commands the plant received in the last step, shape ``(s,)``."""
        return self._applied.copy()

    def _publish(self, new_noise: bool = False) -> None:
        true = self.plant.values()
        if new_noise:
            for name in self._measured:
                self._noise[name] = 0.0
            if self.noise_std > 0:
                for name in self.plant.measurement_names:
                    self._noise[name] = float(self._rng.normal(0.0, self.noise_std))
            for f in self._faults.sensor_faults():
                if f.kind is FaultKind.NOISE and f.signal is not None:
                    self._noise[f.signal] += float(self._rng.normal(0.0, f.value or 0.0))
        for name in self._measured:
            f = self._faults.sensor_fault(name)
            if f is not None and f.kind is FaultKind.NAN:
                self._published[name] = math.nan
            elif f is not None and f.kind is FaultKind.FREEZE:
                self._published[name] = self._frozen[name]
            else:
                self._published[name] = true[name] + self._noise[name]

    def status_word(self, now: float | None = None) -> int:
        """The status word (see `signal_map.StatusBit` and the plant bits)."""
        word = StatusBit(0)
        if self._fallback:
            word |= StatusBit.FALLBACK_ACTIVE
        if self._hb_armed:
            word |= StatusBit.HEARTBEAT_ARMED
        if any(True for _ in self._faults.sensor_faults()):
            word |= StatusBit.SENSOR_FAULT
        if self.comm_faults(now).any:
            word |= StatusBit.COMM_FAULT
        if self.plant.saturated().any():
            word |= StatusBit.SATURATED
        if self.plant.overflow().any():
            word |= StatusBit.OVERFLOW
        if self._alarm_latched:
            word |= StatusBit.ALARM_LATCHED
        if self._lagging:
            word |= StatusBit.LAGGING
        return int(word) | self.plant.plant_bits()

    def read(self, name: str) -> float | int | bool:
        """Current value of one signal, as the servers publish it.

        Raises
        ------
        UnknownSignalError
        """
        sig = self.signal_map[name]
        if sig.role is Role.STATUS:
            return self.status_word()
        if sig.role is Role.TIME:
            return self.plant_time
        if sig.name == "overruns":
            return self.overruns % 65536
        if sig.role is Role.APPLIED_COMMAND:
            return float(self._applied[self._commands.index(name.removesuffix("_applied"))])
        if name in self._published:
            return self._published[name]
        return self._values[name]

    def snapshot(self) -> dict[str, float | int | bool]:
        """Every signal's current value, by name."""
        return {name: self.read(name) for name in self.signal_map.names}

    # ------------------------------------------------------------------ writes
    def validate(self, name: str, value: object) -> float | int | bool:
        """Check a write without applying it; return the value as it would be stored.

        Raises
        ------
        UnknownSignalError
            No such signal.
        ReadOnlySignalError
            The signal is published by the plant.
        SignalValueError
            Wrong type, NaN or infinite, or outside the signal's range.
        """
        sig = self.signal_map[name]
        if not sig.writable:
            raise ReadOnlySignalError(f"{name} is read-only ({sig.role})")
        return sig.validate(value)

    def write(self, name: str, value: object) -> float | int | bool:
        """Validate and apply one write; returns the stored value (see `validate`)."""
        return self.write_many({name: value})[name]

    def write_many(self, values: Mapping[str, object]) -> dict[str, float | int | bool]:
        """Validate every write first, then apply all of them (all or nothing).

        Commands written during fallback are stored and apply when the heartbeat comes
        back. Writing the heartbeat arms the watchdog (first write) or feeds it (a value
        different from the last one).

        Returns
        -------
        dict
            The stored values.

        Raises
        ------
        SignalError
            For the first invalid item; nothing is applied then.
        """
        checked = {name: self.validate(name, v) for name, v in values.items()}
        now = self._clock()
        for name, v in checked.items():
            role = self.signal_map[name].role
            if role is Role.HEARTBEAT:
                self._feed_heartbeat(int(v), now)
            elif role is Role.ALARM_RESET:
                self._values[name] = v  # reads back the last value written
                if v:
                    self.alarm_reset()
            else:
                self._values[name] = v
        return checked

    # --------------------------------------------------------------- heartbeat
    def _feed_heartbeat(self, value: int, now: float) -> None:
        if not self._hb_armed:
            self._hb_armed = True
            self._hb_last_change = now
            if self.heartbeat_timeout > 0:
                _log.info("heartbeat watchdog armed (timeout %g s)", self.heartbeat_timeout)
        elif value != self._values["heartbeat"]:
            if self._fallback:
                _log.info(
                    "heartbeat back after %.3g s: commands apply again", now - self._hb_last_change
                )
                self._fallback = False
            self._hb_last_change = now
        self._values["heartbeat"] = value

    def _gateway_drives(self) -> bool:
        """Whether the mode register hands the outputs to the gateway (AUTO, HOLD, TEST)."""
        modes = [self._values[s.name] for s in self.signal_map.by_role(Role.MODE_REQUEST)]
        return any(m in (Mode.AUTO, Mode.HOLD, Mode.TEST) for m in modes)

    def _check_heartbeat(self, now: float) -> None:
        stale = (
            self._hb_armed
            and self.heartbeat_timeout > 0
            and now - self._hb_last_change >= self.heartbeat_timeout
        )
        if not self._fallback and stale and self._gateway_drives():
            self._fallback = True
            self._alarm_latched = True
            _log.error(
                "heartbeat unchanged for %.3g s in AUTO/HOLD/TEST: safe output %s applied",
                now - self._hb_last_change,
                dict(zip(self._commands, self.safe_output.tolist(), strict=True)),
            )
        elif self._fallback and not self._gateway_drives():
            self._fallback = False
            _log.info("mode register hands the outputs to the HMI: commands apply again")

    def alarm_reset(self) -> None:
        """Clear the latched alarm; it latches again at once while its cause persists."""
        self._alarm_latched = self._fallback or bool(self.plant.overflow().any())
        _log.info("alarm reset%s", " (cause persists)" if self._alarm_latched else "")

    # ------------------------------------------------------------------ faults
    def inject(self, fault: str | Fault) -> Fault:
        """Activate a fault (or run the one-shot ``drop``).

        Parameters
        ----------
        fault : str or Fault
            A spec such as ``"nan:y1"`` (see `faults`).

        Returns
        -------
        Fault

        Raises
        ------
        FaultSpecError
        """
        f = parse_fault(fault, self._measured) if isinstance(fault, str) else fault
        if f.kind in SENSOR_KINDS and f.signal not in self._measured:
            raise FaultSpecError(f"fault {f.spec!r}: {f.signal!r} is not a measured signal")
        if f.kind is FaultKind.DROP:
            self.drop_connections()
            return f
        if f.kind is FaultKind.FREEZE and f.signal is not None:
            current = self._published.get(f.signal, math.nan)
            if math.isnan(current):
                current = self.plant.values()[f.signal]
            self._frozen[f.signal] = current
        self._faults.add(f, self._clock())
        self._publish()
        return f

    def clear(self, selector: str = "all") -> list[Fault]:
        """Deactivate faults: ``"all"``, a kind, a signal name or an exact spec.

        Raises
        ------
        FaultSpecError
            The selector is none of those.
        """
        if not isinstance(selector, str):
            raise FaultSpecError(f"clear selector must be a string, got {selector!r}")
        sel = selector.strip()
        if not (sel == "all" or sel in {str(k) for k in FaultKind} or sel in self._measured):
            sel = parse_fault(sel, self._measured).spec  # raises FaultSpecError if not a spec
        removed = self._faults.clear(sel)
        self._publish()
        return removed

    def faults(self) -> list[Fault]:
        """Active faults."""
        return self._faults.faults()

    def comm_faults(self, now: float | None = None) -> CommFaults:
        """Communication faults in force now (what the servers must do)."""
        return self._faults.comm(self._clock() if now is None else now)

    def add_drop_listener(self, callback: Callable[[], None]) -> None:
        """Register a server's "close all client connections" callback."""
        self._drop_listeners.append(callback)

    def remove_drop_listener(self, callback: Callable[[], None]) -> None:
        """Unregister a callback added with `add_drop_listener`."""
        if callback in self._drop_listeners:
            self._drop_listeners.remove(callback)

    def drop_connections(self) -> None:
        """Close every client connection of every server (the ``drop`` fault)."""
        _log.warning("fault injected: drop (closing all client connections)")
        for cb in list(self._drop_listeners):
            try:
                cb()
            except Exception:  # a broken server must not stop the others from dropping
                _log.exception("drop callback %r failed", cb)

    # ------------------------------------------------------------------- plant
    def set_flow_ratios(self, g1: float | None = None, g2: float | None = None) -> None:
        """Move the tank's valves online (``UnsupportedOperationError`` on the drone)."""
        self.plant.set_flow_ratios(g1, g2)
        _log.info("flow ratios set: g1=%s g2=%s", g1, g2)

    def status(self) -> dict[str, Any]:
        """Plain-data state for the control socket and for tests."""
        word = self.status_word()
        return {
            **self.plant.describe(),
            "speed": self.speed,
            "plant_time": self.plant_time,
            "wall_elapsed": self.wall_elapsed,
            "steps": self._steps,
            "overruns": self.overruns,
            "slipped_steps": self.slipped_steps,
            "heartbeat_timeout": self.heartbeat_timeout,
            "heartbeat_armed": self._hb_armed,
            "fallback_active": self._fallback,
            "safe_output": dict(zip(self._commands, self.safe_output.tolist(), strict=True)),
            "status_word": word,
            "status_bits": self.signal_map.status_bit_names(word),
            "faults": [f.spec for f in self.faults()],
            "values": {
                k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in self.snapshot().items()
            },
        }
