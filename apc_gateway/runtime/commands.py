"""Operator commands to a loop: parse, validate, queue until the next cycle, report.

Commands arrive through the telemetry sink (``on_command(name, payload, source)``, see
:class:`apc_gateway.telemetry.base.TelemetrySink`) on ``apc/<site>/<loop>/cmd/<name>``
with a JSON object as payload. They are **off by default** (``telemetry.commands.enabled``
in the loop file); when off the loop does not even subscribe.

=====================  ===============================================================
``cmd/mode``           ``{"mode": "AUTO"}``: one of ``telemetry.commands.allowed_modes``
``cmd/setpoint``       ``{"output": "y1", "value": 6.0}``: a finite number inside the
                       output's setpoint range (``setpoint_range``, else ``range``)
``cmd/reset_covariance``  ``{}``: reset the estimator covariance
``cmd/ack``            ``{}`` or ``{"output": "y1"}``: acknowledge latched measurements
                       (all, or one output): the loop accepts them as they read now
``cmd/limits``         ``{"output": "y1", "low": 2.0, "high": 8.0}``: the operator limits of
                       an output (either may be left out: unchanged; ``null``: none)
=====================  ===============================================================

Every payload may also carry ``"id"`` (a string of at most 64 printable characters),
echoed in the events so that a client can match its command to the outcome (also in
``command_rejected`` when the payload is a JSON object with a valid ``id``), and ``"by"``
(the same form): who the client says the operator is (the HMI's logged-in user, the
console's ``user@host``), echoed as ``data.by`` for the audit trail; like ``source`` it
is declared by the sender, not authenticated. Anything
else is rejected: an unknown command or field, malformed or non-UTF-8 JSON, a payload over
:data:`MAX_PAYLOAD_BYTES`, a duplicated field, a value of the wrong type.

Each command produces events on the loop's event channel:

* on arrival ``command_accepted`` (info; queued for the next cycle) or
  ``command_rejected`` (warning, ``data.reason``), both with ``data.source`` (the
  sender's session id if it declared one, else ``null``) and ``data.id``;
* at the start of the next cycle, for an accepted one, ``command_applied`` (info) or
  ``command_not_applied`` (warning, ``data.reason``, e.g. AUTO refused because the inputs
  are bad), next to the events the change itself causes (``mode_change``,
  ``covariance_reset``).

A mode command goes through :meth:`ModeMachine.request
<apc_gateway.runtime.modes.ModeMachine.request>`, the same path as the PLC's mode
register (AUTO and MANUAL need good inputs), and the new mode is then written into that
register. A setpoint command replaces the active setpoint until the PLC's setpoint
register of that output *changes* (:class:`SetpointOverrides`).

This module imports no messaging library.
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Final

from apc_gateway.config.models import LoopConfig

from .modes import Mode

__all__ = [
    "COMMANDS",
    "MAX_PAYLOAD_BYTES",
    "MAX_PENDING",
    "AcceptedCommand",
    "AckCommand",
    "Command",
    "CommandError",
    "CommandInbox",
    "CommandRules",
    "LimitsCommand",
    "ModeCommand",
    "ResetCovarianceCommand",
    "SetpointCommand",
    "SetpointOverrides",
    "parse_command",
    "salvage_ids",
]

_log = logging.getLogger(__name__)

COMMANDS: Final = ("mode", "setpoint", "reset_covariance", "ack", "limits")
"""The command names (last chunk of ``apc/<site>/<loop>/cmd/<name>``)."""

MAX_PAYLOAD_BYTES: Final = 1024
"""Largest accepted payload (bytes); every valid command fits in far less."""

MAX_PENDING: Final = 16
"""Accepted commands waiting for the next cycle; more are rejected until it runs."""

_MAX_ID_LEN: Final = 64
_FIELDS: Final[Mapping[str, frozenset[str]]] = {
    "mode": frozenset({"mode", "id", "by"}),
    "setpoint": frozenset({"output", "value", "id", "by"}),
    "reset_covariance": frozenset({"id", "by"}),
    "ack": frozenset({"output", "id", "by"}),
    "limits": frozenset({"output", "low", "high", "id", "by"}),
}

EventFn = Callable[[str, str, str, Mapping[str, Any]], None]
"""``event(kind, severity, message, data)``, e.g. :meth:`ControlLoop.event`."""


class CommandError(ValueError):
    """A command was rejected; the message is the reason (one line, for the event)."""


# --------------------------------------------------------------------------------------
# commands
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class ModeCommand:
    """``cmd/mode``: request a mode (through the mode machine, like the PLC register)."""

    mode: Mode
    id: str | None = None
    by: str | None = None
    name: ClassVar[str] = "mode"

    def data(self) -> dict[str, Any]:
        """The command's fields for an event."""
        return {"command": self.name, "mode": self.mode.name, "id": self.id, "by": self.by}

    def describe(self) -> str:
        """One line for a human."""
        return f"mode {self.mode.name}"


@dataclass(frozen=True, kw_only=True)
class SetpointCommand:
    """``cmd/setpoint``: replace the active setpoint of one output."""

    output: str
    index: int
    value: float
    id: str | None = None
    by: str | None = None
    name: ClassVar[str] = "setpoint"

    def data(self) -> dict[str, Any]:
        """The command's fields for an event."""
        return {
            "command": self.name,
            "output": self.output,
            "value": self.value,
            "id": self.id,
            "by": self.by,
        }

    def describe(self) -> str:
        """One line for a human."""
        return f"setpoint {self.output} = {self.value:g}"


@dataclass(frozen=True, kw_only=True)
class ResetCovarianceCommand:
    """``cmd/reset_covariance``: reset the estimator's covariance now."""

    id: str | None = None
    by: str | None = None
    name: ClassVar[str] = "reset_covariance"

    def data(self) -> dict[str, Any]:
        """The command's fields for an event."""
        return {"command": self.name, "id": self.id, "by": self.by}

    def describe(self) -> str:
        """One line for a human."""
        return "reset covariance"


@dataclass(frozen=True, kw_only=True)
class AckCommand:
    """``cmd/ack``: acknowledge latched measurements (one output, or all when None)."""

    output: str | None = None
    id: str | None = None
    by: str | None = None
    name: ClassVar[str] = "ack"

    def data(self) -> dict[str, Any]:
        """The command's fields for an event."""
        return {"command": self.name, "output": self.output, "id": self.id, "by": self.by}

    def describe(self) -> str:
        """One line for a human."""
        return f"acknowledge {self.output or 'all outputs'}"


@dataclass(frozen=True, kw_only=True)
class LimitsCommand:
    """``cmd/limits``: the operator limits of one output (None: unchanged; NaN: none)."""

    output: str
    index: int
    low: float | None = None
    high: float | None = None
    id: str | None = None
    by: str | None = None
    name: ClassVar[str] = "limits"

    def data(self) -> dict[str, Any]:
        """The command's fields for an event."""

        def shown(v: float | None) -> float | str | None:
            return "none" if v is not None and math.isnan(v) else v

        return {
            "command": self.name,
            "output": self.output,
            "low": shown(self.low),
            "high": shown(self.high),
            "id": self.id,
            "by": self.by,
        }

    def describe(self) -> str:
        """One line for a human."""
        return f"limits of {self.output}"


Command = ModeCommand | SetpointCommand | ResetCovarianceCommand | AckCommand | LimitsCommand
"""A validated command."""


@dataclass(frozen=True)
class CommandRules:
    """What a loop accepts: its outputs, their setpoint ranges, the allowed modes.

    Attributes
    ----------
    outputs : tuple of str
        Output names, in controller order.
    setpoint_ranges : tuple of (float, float)
        Inclusive setpoint range of each output (eng. units).
    allowed_modes : frozenset of Mode
        Modes a ``cmd/mode`` may request.
    """

    outputs: tuple[str, ...]
    setpoint_ranges: tuple[tuple[float, float], ...]
    allowed_modes: frozenset[Mode]

    @classmethod
    def from_config(cls, config: LoopConfig) -> CommandRules:
        """The rules of a loop file (``outputs`` and ``telemetry.commands``).

        Parameters
        ----------
        config : LoopConfig

        Returns
        -------
        CommandRules
        """
        return cls(
            outputs=tuple(o.name for o in config.outputs),
            setpoint_ranges=tuple(
                (float(lo), float(hi))
                for lo, hi in (o.setpoint_range or o.range for o in config.outputs)
            ),
            allowed_modes=frozenset(Mode[m] for m in config.telemetry.commands.allowed_modes),
        )


# --------------------------------------------------------------------------------------
# parsing
# --------------------------------------------------------------------------------------
def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise CommandError(f"duplicate field {_short(key)}")
        out[key] = value
    return out


def _decode(payload: bytes) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise CommandError(f"payload must be bytes, got {type(payload).__name__}")
    size = len(payload)
    if size > MAX_PAYLOAD_BYTES:
        raise CommandError(f"payload too large ({size} bytes > {MAX_PAYLOAD_BYTES})")
    if size == 0:
        raise CommandError("empty payload: expected a JSON object")
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError:
        raise CommandError("payload is not UTF-8") from None
    try:
        doc = json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise CommandError(f"malformed JSON: {exc.msg} at position {exc.pos}") from None
    except RecursionError:
        raise CommandError("malformed JSON: nested too deeply") from None
    if not isinstance(doc, dict):
        raise CommandError(f"payload must be a JSON object, got {type(doc).__name__}")
    return doc


def _request_id(doc: Mapping[str, Any], field: str = "id") -> str | None:
    rid = doc.get(field)
    if rid is None:
        return None
    if not isinstance(rid, str) or not 0 < len(rid) <= _MAX_ID_LEN or not rid.isprintable():
        raise CommandError(f"{field} must be a string of 1..{_MAX_ID_LEN} printable characters")
    return rid


def salvage_ids(payload: bytes) -> tuple[str | None, str | None]:
    """The ``id`` and ``by`` of a payload that failed validation, where they are valid.

    Parameters
    ----------
    payload : bytes

    Returns
    -------
    (id, by) : (str or None, str or None)
        ``None`` for a field that is absent, invalid, or in a payload that is not a JSON
        object (a rejection of such a payload cannot be matched to its request).
    """
    try:
        doc = _decode(payload)
    except CommandError:
        return None, None
    out: list[str | None] = []
    for field in ("id", "by"):
        try:
            out.append(_request_id(doc, field))
        except CommandError:
            out.append(None)
    return out[0], out[1]


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandError(f"{what} must be a number, got {_short(value)}")
    try:
        x = float(value)
    except OverflowError:  # an integer too large for a float
        raise CommandError(f"{what} must be a finite number, got {_short(value)}") from None
    if not math.isfinite(x):
        raise CommandError(f"{what} must be a finite number, got {_short(value)}")
    return x


def parse_command(name: str, payload: bytes, rules: CommandRules) -> Command:
    """Parse and validate one command against a loop's rules.

    Parameters
    ----------
    name : str
        The command name (key chunk after ``cmd/``).
    payload : bytes
        UTF-8 JSON object, at most :data:`MAX_PAYLOAD_BYTES`.
    rules : CommandRules
        What the loop accepts.

    Returns
    -------
    ModeCommand or SetpointCommand or ResetCovarianceCommand or AckCommand or LimitsCommand

    Raises
    ------
    CommandError
        With the reason: unknown command, malformed JSON, unknown or missing field,
        unknown output, value not finite or outside the setpoint range, mode not allowed.
    """
    if name not in COMMANDS:
        raise CommandError(f"unknown command {_short(name)} (commands: {', '.join(COMMANDS)})")
    doc = _decode(payload)
    unknown = sorted(set(doc) - _FIELDS[name])
    if unknown:
        allowed = ", ".join(sorted(_FIELDS[name]))
        raise CommandError(f"unknown field {_short(unknown[0])} in {name} (fields: {allowed})")
    rid = _request_id(doc)
    by = _request_id(doc, "by")
    if name == "mode":
        if "mode" not in doc:
            raise CommandError("missing field 'mode'")
        value = doc["mode"]
        if not isinstance(value, str) or value not in Mode.__members__:
            raise CommandError(
                f"unknown mode {_short(value)} (modes: {', '.join(Mode.__members__)})"
            )
        mode = Mode[value]
        if mode not in rules.allowed_modes:
            allowed = ", ".join(m.name for m in sorted(rules.allowed_modes)) or "none"
            raise CommandError(
                f"mode {mode.name} is not allowed by telemetry.commands.allowed_modes "
                f"(allowed: {allowed})"
            )
        return ModeCommand(mode=mode, id=rid, by=by)
    if name == "setpoint":
        for field in ("output", "value"):
            if field not in doc:
                raise CommandError(f"missing field {field!r}")
        output = doc["output"]
        if not isinstance(output, str) or output not in rules.outputs:
            raise CommandError(
                f"unknown output {_short(output)} (outputs: {', '.join(rules.outputs)})"
            )
        index = rules.outputs.index(output)
        value = _number(doc["value"], "value")
        lo, hi = rules.setpoint_ranges[index]
        if not lo <= value <= hi:
            raise CommandError(
                f"value {value:g} is outside the setpoint range [{lo:g}, {hi:g}] of {output}"
            )
        return SetpointCommand(output=output, index=index, value=value, id=rid, by=by)
    if name == "limits":
        output = doc.get("output")
        if not isinstance(output, str) or output not in rules.outputs:
            raise CommandError(
                f"unknown output {_short(output)} (outputs: {', '.join(rules.outputs)})"
            )
        if "low" not in doc and "high" not in doc:
            raise CommandError("give 'low', 'high' or both (null removes a limit)")
        bounds = {
            key: (
                None if key not in doc else math.nan if doc[key] is None else _number(doc[key], key)
            )
            for key in ("low", "high")
        }
        return LimitsCommand(
            output=output,
            index=rules.outputs.index(output),
            low=bounds["low"],
            high=bounds["high"],
            id=rid,
            by=by,
        )
    if name == "ack":
        output = doc.get("output")
        if output is not None and (not isinstance(output, str) or output not in rules.outputs):
            raise CommandError(
                f"unknown output {_short(output)} (outputs: {', '.join(rules.outputs)})"
            )
        return AckCommand(output=output, id=rid, by=by)
    return ResetCovarianceCommand(id=rid, by=by)


# --------------------------------------------------------------------------------------
# the inbox of one loop
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AcceptedCommand:
    """A validated command waiting for the next cycle.

    Attributes
    ----------
    command : Command
    source : str
        Who sent it, if the transport said (``""`` otherwise; not authenticated).
    """

    command: Command
    source: str = ""


class CommandInbox:
    """Receive a loop's commands, report each one, queue the accepted for the next cycle.

    Single-threaded: :meth:`receive` (the sink's ``on_command``) and :meth:`drain` run on
    the loop's asyncio loop.

    Parameters
    ----------
    rules : CommandRules
        What the loop accepts.
    event : callable
        ``event(kind, severity, message, data)`` publishes one event (never blocks).
    max_pending : int
        Accepted commands kept for the next cycle; more are rejected.
    """

    def __init__(self, rules: CommandRules, event: EventFn, *, max_pending: int = MAX_PENDING):
        if isinstance(max_pending, bool) or not isinstance(max_pending, int) or max_pending < 1:
            raise ValueError(f"max_pending must be an integer >= 1, got {max_pending!r}")
        self.rules = rules
        self._event = event
        self._max_pending = max_pending
        self._queue: deque[AcceptedCommand] = deque()
        self._rejected_in_a_row = 0
        self.accepted = 0
        self.rejected = 0

    @classmethod
    def for_loop(cls, config: LoopConfig, event: EventFn) -> CommandInbox:
        """The inbox of a loop file's loop.

        Parameters
        ----------
        config : LoopConfig
        event : callable
            ``event(kind, severity, message, data)``.

        Returns
        -------
        CommandInbox
        """
        return cls(CommandRules.from_config(config), event)

    @property
    def pending(self) -> int:
        """Accepted commands waiting for the next cycle."""
        return len(self._queue)

    def receive(self, name: str, payload: bytes, source: str = "") -> None:
        """Validate one command and queue it, publishing ``command_accepted`` or ``_rejected``.

        Parameters
        ----------
        name : str
            Command name (key chunk after ``cmd/``).
        payload : bytes
            The raw payload.
        source : str
            Sender, if known (``""`` otherwise).
        """
        src = source or None
        try:
            command = parse_command(name, payload, self.rules)
            if len(self._queue) >= self._max_pending:
                raise CommandError(f"{self._max_pending} commands already wait for the next cycle")
        except CommandError as exc:
            self._reject(name, str(exc), src, payload)
            return
        self._queue.append(AcceptedCommand(command, source))
        self.accepted += 1
        self._rejected_in_a_row = 0
        _log.info("command %s accepted (source %s)", command.describe(), src or "unknown")
        self._event(
            "command_accepted",
            "info",
            f"command {command.describe()} accepted; applied at the next cycle",
            {**command.data(), "source": src},
        )

    def _reject(self, name: str, reason: str, source: str | None, payload: bytes = b"") -> None:
        self.rejected += 1
        self._rejected_in_a_row += 1
        rid, by = salvage_ids(payload) if isinstance(payload, bytes | bytearray) else (None, None)
        shown = _short(name)
        if self._rejected_in_a_row == 1:  # on the edge: a flood of bad commands logs once
            _log.warning("command %s rejected (source %s): %s", shown, source or "unknown", reason)
        else:
            _log.debug(
                "command %s rejected (%d in a row): %s", shown, self._rejected_in_a_row, reason
            )
        self._event(
            "command_rejected",
            "warning",
            f"command {shown} rejected: {reason}",
            {"command": name[:64], "reason": reason, "source": source, "id": rid, "by": by},
        )

    def drain(self) -> list[AcceptedCommand]:
        """Take the commands accepted since the last call, oldest first."""
        out = list(self._queue)
        self._queue.clear()
        return out

    def applied(self, accepted: AcceptedCommand, detail: str) -> None:
        """Report that an accepted command took effect (``command_applied``).

        Parameters
        ----------
        accepted : AcceptedCommand
        detail : str
            What changed, one line.
        """
        cmd = accepted.command
        _log.info("command %s applied: %s", cmd.describe(), detail)
        self._event(
            "command_applied",
            "info",
            f"command {cmd.describe()} applied: {detail}",
            {**cmd.data(), "source": accepted.source or None, "detail": detail},
        )

    def not_applied(self, accepted: AcceptedCommand, reason: str) -> None:
        """Report that an accepted command could not take effect (``command_not_applied``).

        Parameters
        ----------
        accepted : AcceptedCommand
        reason : str
            Why, one line (e.g. ``"AUTO refused: inputs are bad"``).
        """
        cmd = accepted.command
        _log.warning("command %s not applied: %s", cmd.describe(), reason)
        self._event(
            "command_not_applied",
            "warning",
            f"command {cmd.describe()} not applied: {reason}",
            {**cmd.data(), "source": accepted.source or None, "reason": reason},
        )


# --------------------------------------------------------------------------------------
# precedence of command setpoints over the PLC's setpoint registers
# --------------------------------------------------------------------------------------
class SetpointOverrides:
    """Setpoints set by a command, held until the PLC's setpoint register changes.

    After :meth:`hold`, the first good, in-range register value read becomes the
    reference; while the register keeps that value the command's setpoint stays active,
    and the first *different* good value ends the hold (the register is in charge again).
    A register write that lands in the same cycle as the command therefore loses to it;
    a later one wins. An output without a setpoint register keeps the command's value
    until the next command (or a restart).
    """

    def __init__(self) -> None:
        self._held: dict[str, float | None] = {}

    @property
    def held(self) -> frozenset[str]:
        """Outputs whose setpoint a command holds now."""
        return frozenset(self._held)

    def hold(self, output: str) -> None:
        """A command has just set the setpoint of `output`."""
        self._held[output] = None

    def register_in_charge(self, output: str, register_value: float) -> bool:
        """Whether the register's good, in-range `register_value` is the active setpoint.

        Parameters
        ----------
        output : str
        register_value : float
            This cycle's value of the output's setpoint register.

        Returns
        -------
        bool
            ``True`` when no command holds `output` (any more); ``False`` while one does.
        """
        if output not in self._held:
            return True
        reference = self._held[output]
        if reference is None:
            self._held[output] = register_value
            return False
        if register_value == reference:
            return False
        del self._held[output]
        _log.info(
            "setpoint register of %s changed (%g -> %g): it is the active setpoint again",
            output,
            reference,
            register_value,
        )
        return True
