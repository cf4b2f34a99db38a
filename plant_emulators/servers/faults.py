"""Fault injection: the grammar of fault specs and the set of active faults.

A fault spec is a short string, the same on the command line (``--fault SPEC``), on the
control socket (``{"fault": "SPEC"}``) and in the Python API (`PlantRunner.inject`):

=====================  ==================================================================
``nan:SIGNAL``         the published value of a measurement becomes NaN
``freeze:SIGNAL``      the published value stops updating (holds the value at injection)
``noise:SIGNAL:STD``   gaussian noise of standard deviation STD (signal unit) is added
``silence[:SECONDS]``  the servers stop answering (Modbus: no reply at all, the TCP
                       connection stays open; OPC UA: replies delayed until the silence
                       ends); without SECONDS it lasts until cleared
``exception:CODE``     every Modbus request gets exception response CODE (4 =
                       SLAVE_DEVICE_FAILURE, 6 = SLAVE_DEVICE_BUSY, 11 = GATEWAY_TARGET
                       DEVICE_FAILED_TO_RESPOND, ...); OPC UA reads and writes of plant
                       variables get ``BadDeviceFailure``
``delay:MS``           every reply is delayed by MS milliseconds
``drop``               close every client connection now (one shot, not a lasting state)
=====================  ==================================================================

Sensor faults on one signal replace each other (one per signal, the last one wins);
``silence``, ``exception`` and ``delay`` are one each. Clearing takes a selector:
``all``, a kind (``nan``, ``silence``, ...), a signal name (its sensor fault) or an exact
spec.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Collection, Iterable
from dataclasses import dataclass

__all__ = [
    "COMM_KINDS",
    "MODBUS_EXCEPTION_CODES",
    "SENSOR_KINDS",
    "CommFaults",
    "Fault",
    "FaultKind",
    "FaultSet",
    "FaultSpecError",
    "parse_fault",
]

_log = logging.getLogger(__name__)


class FaultSpecError(ValueError):
    """A fault spec or clear selector could not be parsed or names an unknown signal."""


class FaultKind(enum.StrEnum):
    """The kinds of injectable faults."""

    NAN = "nan"
    FREEZE = "freeze"
    NOISE = "noise"
    SILENCE = "silence"
    EXCEPTION = "exception"
    DELAY = "delay"
    DROP = "drop"


SENSOR_KINDS = frozenset({FaultKind.NAN, FaultKind.FREEZE, FaultKind.NOISE})
"""Faults that act on one published signal."""

COMM_KINDS = frozenset({FaultKind.SILENCE, FaultKind.EXCEPTION, FaultKind.DELAY})
"""Faults that act on the protocol servers."""

MODBUS_EXCEPTION_CODES: dict[int, str] = {
    1: "ILLEGAL_FUNCTION",
    2: "ILLEGAL_DATA_ADDRESS",
    3: "ILLEGAL_DATA_VALUE",
    4: "SLAVE_DEVICE_FAILURE",
    5: "ACKNOWLEDGE",
    6: "SLAVE_DEVICE_BUSY",
    7: "NEGATIVE_ACKNOWLEDGE",
    8: "MEMORY_PARITY_ERROR",
    10: "GATEWAY_PATH_UNAVAILABLE",
    11: "GATEWAY_TARGET_DEVICE_FAILED_TO_RESPOND",
}
"""Exception codes ``exception:CODE`` accepts (Modbus application protocol, sec. 7)."""


@dataclass(frozen=True)
class Fault:
    """One parsed fault.

    Attributes
    ----------
    kind : FaultKind
    signal : str or None
        Target of a sensor fault.
    value : float or None
        ``noise``: standard deviation (signal unit); ``silence``: duration in s (None:
        until cleared); ``exception``: the code; ``delay``: milliseconds.
    """

    kind: FaultKind
    signal: str | None = None
    value: float | None = None

    @property
    def spec(self) -> str:
        """Canonical spec string, parseable by `parse_fault`."""
        parts = [str(self.kind)]
        if self.signal is not None:
            parts.append(self.signal)
        if self.value is not None:
            v = self.value
            parts.append(str(int(v)) if float(v).is_integer() else repr(float(v)))
        return ":".join(parts)

    @property
    def key(self) -> tuple[str, str | None]:
        """Slot in a `FaultSet`: one sensor fault per signal, one of each comm fault."""
        if self.kind in SENSOR_KINDS:
            return ("sensor", self.signal)
        return (str(self.kind), None)

    def __str__(self) -> str:
        return self.spec


def _number(text: str, what: str, spec: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {spec!r}: {what} must be a number, got {text!r}") from None
    if not math.isfinite(x) or x < 0:
        raise FaultSpecError(f"fault {spec!r}: {what} must be a finite number >= 0, got {text!r}")
    return x


def parse_fault(spec: str, signals: Collection[str] | None = None) -> Fault:
    """Parse a fault spec (see the module docstring).

    Parameters
    ----------
    spec : str
        E.g. ``"nan:y1"``, ``"noise:y1:0.05"``, ``"silence:5"``, ``"exception:4"``,
        ``"delay:200"``, ``"drop"``.
    signals : collection of str, optional
        Names a sensor fault may target; None accepts any name.

    Returns
    -------
    Fault

    Raises
    ------
    FaultSpecError
        Unknown kind, wrong number of fields, bad number or unknown signal.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise FaultSpecError(f"fault spec must be a non-empty string, got {spec!r}")
    parts = spec.strip().split(":")
    try:
        kind = FaultKind(parts[0].strip().lower())
    except ValueError:
        kinds = ", ".join(k.value for k in FaultKind)
        raise FaultSpecError(
            f"fault {spec!r}: unknown kind {parts[0]!r} (kinds: {kinds})"
        ) from None
    args = [p.strip() for p in parts[1:]]
    usage = {
        FaultKind.NAN: "nan:SIGNAL",
        FaultKind.FREEZE: "freeze:SIGNAL",
        FaultKind.NOISE: "noise:SIGNAL:STD",
        FaultKind.SILENCE: "silence[:SECONDS]",
        FaultKind.EXCEPTION: "exception:CODE",
        FaultKind.DELAY: "delay:MS",
        FaultKind.DROP: "drop",
    }[kind]
    n_args = {
        FaultKind.NAN: (1,),
        FaultKind.FREEZE: (1,),
        FaultKind.NOISE: (2,),
        FaultKind.SILENCE: (0, 1),
        FaultKind.EXCEPTION: (1,),
        FaultKind.DELAY: (1,),
        FaultKind.DROP: (0,),
    }[kind]
    if len(args) not in n_args or any(not a for a in args):
        raise FaultSpecError(f"fault {spec!r}: expected {usage}")
    if kind in SENSOR_KINDS:
        signal = args[0]
        if signals is not None and signal not in signals:
            raise FaultSpecError(
                f"fault {spec!r}: unknown signal {signal!r} (sensor faults apply to: "
                f"{', '.join(signals)})"
            )
        value = _number(args[1], "the noise standard deviation", spec) if len(args) > 1 else None
        return Fault(kind, signal, value)
    if kind is FaultKind.SILENCE:
        if not args:
            return Fault(kind)
        seconds = _number(args[0], "the duration in seconds", spec)
        if seconds == 0:
            raise FaultSpecError(f"fault {spec!r}: the duration must be > 0 s")
        return Fault(kind, None, seconds)
    if kind is FaultKind.EXCEPTION:
        code = _number(args[0], "the exception code", spec)
        if not code.is_integer() or int(code) not in MODBUS_EXCEPTION_CODES:
            codes = ", ".join(f"{c} {n}" for c, n in MODBUS_EXCEPTION_CODES.items())
            raise FaultSpecError(f"fault {spec!r}: unknown Modbus exception code (codes: {codes})")
        return Fault(kind, None, float(int(code)))
    if kind is FaultKind.DELAY:
        return Fault(kind, None, _number(args[0], "the delay in milliseconds", spec))
    return Fault(kind)


@dataclass(frozen=True)
class CommFaults:
    """What the protocol servers must do now.

    Attributes
    ----------
    silent : bool
        Send no reply at all (Modbus) / hold replies (OPC UA).
    silence_remaining : float
        Wall seconds until the silence ends (inf: until cleared, 0: not silent).
    exception_code : int or None
        Answer every request with this Modbus exception code.
    delay : float
        Delay every reply by this many seconds.
    """

    silent: bool = False
    silence_remaining: float = 0.0
    exception_code: int | None = None
    delay: float = 0.0

    @property
    def any(self) -> bool:
        """True when any communication fault is active."""
        return self.silent or self.exception_code is not None or self.delay > 0.0


@dataclass
class _Active:
    fault: Fault
    since: float
    until: float  # wall time it expires, inf for never


class FaultSet:
    """The faults active now, with start and expiry times on the runner's wall clock."""

    def __init__(self) -> None:
        self._active: dict[tuple[str, str | None], _Active] = {}

    def add(self, fault: Fault, now: float) -> Fault | None:
        """Activate a fault; returns the fault it replaced in the same slot, if any."""
        if fault.kind is FaultKind.DROP:
            raise FaultSpecError("drop is a one-shot action, not a lasting fault")
        until = math.inf
        if fault.kind is FaultKind.SILENCE and fault.value is not None:
            until = now + fault.value
        old = self._active.get(fault.key)
        self._active[fault.key] = _Active(fault, now, until)
        _log.warning("fault injected: %s", fault.spec)
        return old.fault if old else None

    def clear(self, selector: str = "all") -> list[Fault]:
        """Deactivate the faults a selector matches and return them.

        Parameters
        ----------
        selector : str
            ``"all"``, a kind (``"nan"``), a signal name (its sensor fault) or an exact
            spec (``"nan:y1"``). A selector matching nothing is not an error.
        """
        sel = selector.strip()
        removed = []
        for key, act in list(self._active.items()):
            f = act.fault
            if sel in ("all", str(f.kind), f.spec) or (f.signal is not None and sel == f.signal):
                removed.append(f)
                del self._active[key]
                _log.info("fault cleared: %s", f.spec)
        return removed

    def expire(self, now: float) -> list[Fault]:
        """Remove faults whose duration is over (silence); returns them."""
        expired = []
        for key, act in list(self._active.items()):
            if act.until <= now:
                expired.append(act.fault)
                del self._active[key]
                _log.info("fault ended: %s (after %.3g s)", act.fault.spec, now - act.since)
        return expired

    def faults(self) -> list[Fault]:
        """Active faults in injection order."""
        return [a.fault for a in self._active.values()]

    def sensor_fault(self, signal: str) -> Fault | None:
        """The sensor fault on ``signal``, if any."""
        act = self._active.get(("sensor", signal))
        return act.fault if act else None

    def sensor_faults(self) -> Iterable[Fault]:
        """All active sensor faults."""
        return [a.fault for k, a in self._active.items() if k[0] == "sensor"]

    def comm(self, now: float) -> CommFaults:
        """The communication faults in force at wall time ``now``."""
        silence = self._active.get((str(FaultKind.SILENCE), None))
        exc = self._active.get((str(FaultKind.EXCEPTION), None))
        delay = self._active.get((str(FaultKind.DELAY), None))
        silent = silence is not None and silence.until > now
        return CommFaults(
            silent=silent,
            silence_remaining=(silence.until - now) if silent and silence else 0.0,
            exception_code=int(exc.fault.value) if exc and exc.fault.value is not None else None,
            delay=(delay.fault.value or 0.0) / 1000.0 if delay else 0.0,
        )

    def __len__(self) -> int:
        return len(self._active)
