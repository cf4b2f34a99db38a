"""Operator commands: parsing and validation, the inbox, setpoint precedence, and how a
control loop applies them at the next cycle (no transport: a recording sink)."""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from apc_gateway.config import load_loop_config
from apc_gateway.config.models import CommandsConfig, LoopConfig, PersistenceConfig
from apc_gateway.fieldbus.base import FieldbusError, Quality, Reading, SignalValue
from apc_gateway.runtime import ControlLoop, ManualClock, Mode, SignalPlan
from apc_gateway.runtime.commands import (
    COMMANDS,
    MAX_PAYLOAD_BYTES,
    CommandError,
    CommandInbox,
    CommandRules,
    ModeCommand,
    ResetCovarianceCommand,
    SetpointCommand,
    SetpointOverrides,
    parse_command,
    salvage_ids,
)
from apc_gateway.telemetry.base import CommandCallback, StateProvider

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "quadtank-modbus.toml"


def _config(enabled: bool = True, allowed: list[str] | None = None) -> LoopConfig:
    base = load_loop_config(CONFIG)
    commands = CommandsConfig(
        enabled=enabled, allowed_modes=allowed or ["MONITOR", "MANUAL", "AUTO", "HOLD"]
    )
    telemetry = base.telemetry.model_copy(update={"commands": commands})
    return base.model_copy(update={"telemetry": telemetry, "persistence": PersistenceConfig()})


@pytest.fixture
def rules() -> CommandRules:
    return CommandRules.from_config(_config(allowed=["MONITOR", "MANUAL", "AUTO"]))


def _parse(name: str, doc: Any, rules: CommandRules) -> Any:
    payload = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    return parse_command(name, payload, rules)


# --------------------------------------------------------------------------------------
# parsing
# --------------------------------------------------------------------------------------
def test_rules_come_from_the_loop_file(rules: CommandRules) -> None:
    assert rules.outputs == ("y1", "y2")
    assert rules.setpoint_ranges == ((0.5, 9.5), (0.5, 9.5))
    assert rules.allowed_modes == {Mode.MONITOR, Mode.MANUAL, Mode.AUTO}
    assert COMMANDS == ("mode", "setpoint", "reset_covariance", "ack", "limits")


def test_setpoint_range_falls_back_to_the_output_range() -> None:
    cfg = _config()
    outputs = [cfg.outputs[0].model_copy(update={"setpoint_range": None}), cfg.outputs[1]]
    rules = CommandRules.from_config(cfg.model_copy(update={"outputs": outputs}))
    assert rules.setpoint_ranges[0] == (0.0, 10.0)


def test_valid_commands(rules: CommandRules) -> None:
    assert _parse("mode", {"mode": "AUTO"}, rules) == ModeCommand(mode=Mode.AUTO)
    sp = _parse("setpoint", {"output": "y2", "value": 6, "id": "op-42"}, rules)
    assert sp == SetpointCommand(output="y2", index=1, value=6.0, id="op-42")
    assert isinstance(sp.value, float)
    assert _parse("reset_covariance", {}, rules) == ResetCovarianceCommand()
    assert _parse("setpoint", {"output": "y1", "value": 0.5}, rules).value == 0.5  # inclusive
    assert _parse("setpoint", {"output": "y1", "value": 9.5}, rules).value == 9.5


def test_event_data_of_commands(rules: CommandRules) -> None:
    cmd = _parse("setpoint", {"output": "y1", "value": 6.0, "id": "a", "by": "ann"}, rules)
    assert cmd.data() == {
        "command": "setpoint",
        "output": "y1",
        "value": 6.0,
        "id": "a",
        "by": "ann",
    }
    assert cmd.describe() == "setpoint y1 = 6"
    assert ModeCommand(mode=Mode.HOLD).data() == {
        "command": "mode",
        "mode": "HOLD",
        "id": None,
        "by": None,
    }


def test_rejections_carry_the_id_and_by_when_they_can() -> None:
    assert salvage_ids(b'{"mode": "RUN", "id": "r-1", "by": "ann"}') == ("r-1", "ann")
    assert salvage_ids(b'{"mode": "RUN", "id": 7}') == (None, None)
    assert salvage_ids(b"[1, 2]") == (None, None)
    assert salvage_ids(b"not json") == (None, None)


@pytest.mark.parametrize(
    ("name", "payload", "reason"),
    [
        ("start", b"{}", "unknown command 'start'"),
        ("Mode", b'{"mode": "AUTO"}', "unknown command 'Mode'"),
        ("", b"{}", "unknown command ''"),
        ("mode", b"", "empty payload"),
        ("mode", b'{"mode": "AUTO"', "malformed JSON"),
        ("mode", b"AUTO", "malformed JSON"),
        ("mode", b"\xff\xfe", "not UTF-8"),
        ("mode", b'["AUTO"]', "must be a JSON object, got list"),
        ("mode", b'"AUTO"', "must be a JSON object, got str"),
        ("mode", b'{"mode": "AUTO", "mode": "HOLD"}', "duplicate field 'mode'"),
        ("mode", b"{}", "missing field 'mode'"),
        ("mode", b'{"mode": "auto"}', "unknown mode 'auto'"),
        ("mode", b'{"mode": 2}', "unknown mode 2"),
        ("mode", b'{"mode": "HOLD"}', "mode HOLD is not allowed"),
        ("mode", b'{"mode": "AUTO", "force": true}', "unknown field 'force'"),
        ("setpoint", b'{"output": "y3", "value": 5}', "unknown output 'y3' (outputs: y1, y2)"),
        ("setpoint", b'{"output": ["y1"], "value": 5}', "unknown output"),
        ("setpoint", b'{"value": 5}', "missing field 'output'"),
        ("setpoint", b'{"output": "y1"}', "missing field 'value'"),
        ("setpoint", b'{"output": "y1", "value": "6"}', "value must be a number, got '6'"),
        ("setpoint", b'{"output": "y1", "value": true}', "value must be a number"),
        ("setpoint", b'{"output": "y1", "value": null}', "value must be a number"),
        ("setpoint", b'{"output": "y1", "value": NaN}', "must be a finite number"),
        ("setpoint", b'{"output": "y1", "value": Infinity}', "must be a finite number"),
        ("setpoint", b'{"output": "y1", "value": 1e999}', "must be a finite number"),
        ("setpoint", b'{"output": "y1", "value": 1' + b"0" * 400 + b"}", "finite number"),
        ("setpoint", b'{"output": "y1", "value": 9.51}', "outside the setpoint range [0.5, 9.5]"),
        ("setpoint", b'{"output": "y2", "value": -1}', "outside the setpoint range"),
        ("reset_covariance", b'{"now": 1}', "unknown field 'now'"),
        ("reset_covariance", b'{"id": 7}', "id must be a string"),
        ("reset_covariance", b'{"id": ""}', "id must be a string"),
        ("reset_covariance", b'{"id": "a\\nb"}', "printable"),
        ("reset_covariance", json.dumps({"id": "x" * 65}).encode(), "id must be a string"),
    ],
)
def test_invalid_commands_are_rejected_with_a_reason(
    rules: CommandRules, name: str, payload: bytes, reason: str
) -> None:
    with pytest.raises(CommandError) as info:
        parse_command(name, payload, rules)
    assert reason in str(info.value)
    assert isinstance(info.value, ValueError)
    assert "\n" not in str(info.value)


def test_oversized_and_deeply_nested_payloads(rules: CommandRules) -> None:
    big = json.dumps({"mode": "AUTO", "id": "x"}).encode() + b" " * MAX_PAYLOAD_BYTES
    with pytest.raises(CommandError, match="payload too large"):
        parse_command("mode", big, rules)
    deep = b"[" * 500 + b"]" * 500
    with pytest.raises(CommandError, match="must be a JSON object"):
        parse_command("mode", deep, rules)


def test_long_names_are_shortened_in_reasons(rules: CommandRules) -> None:
    with pytest.raises(CommandError) as info:
        parse_command("x" * 500, b"{}", rules)
    assert len(str(info.value)) < 120


def test_no_allowed_mode_at_all() -> None:
    rules = CommandRules(("y",), ((0.0, 1.0),), frozenset())
    with pytest.raises(CommandError, match=r"allowed: none"):
        parse_command("mode", b'{"mode": "MONITOR"}', rules)


# --------------------------------------------------------------------------------------
# the inbox
# --------------------------------------------------------------------------------------
class Events:
    def __init__(self) -> None:
        self.items: list[dict[str, Any]] = []

    def __call__(self, kind: str, severity: str, message: str, data: Mapping[str, Any]) -> None:
        self.items.append({"kind": kind, "severity": severity, "message": message, **data})

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.items]


def test_inbox_reports_every_command_and_queues_the_accepted(rules: CommandRules) -> None:
    events = Events()
    inbox = CommandInbox(rules, events)
    inbox.receive("mode", b'{"mode": "AUTO", "id": "1"}', "a1b2")
    inbox.receive("setpoint", b'{"output": "y1", "value": 99}', "")
    inbox.receive("reset_covariance", b"{}")
    assert events.kinds() == ["command_accepted", "command_rejected", "command_accepted"]
    first, rejected, _ = events.items
    assert first["severity"] == "info" and first["source"] == "a1b2" and first["id"] == "1"
    assert first["command"] == "mode" and first["mode"] == "AUTO"
    assert rejected["severity"] == "warning" and rejected["source"] is None
    assert "outside the setpoint range" in rejected["reason"]
    assert rejected["reason"] in rejected["message"]
    assert inbox.pending == 2 and (inbox.accepted, inbox.rejected) == (2, 1)
    drained = inbox.drain()
    assert [a.command.name for a in drained] == ["mode", "reset_covariance"]
    assert drained[0].source == "a1b2"
    assert inbox.pending == 0 and inbox.drain() == []


def test_inbox_is_bounded(rules: CommandRules) -> None:
    events = Events()
    inbox = CommandInbox(rules, events, max_pending=2)
    for _ in range(3):
        inbox.receive("reset_covariance", b"{}")
    assert events.kinds() == ["command_accepted", "command_accepted", "command_rejected"]
    assert "already wait for the next cycle" in events.items[-1]["reason"]
    inbox.drain()
    inbox.receive("reset_covariance", b"{}")
    assert events.kinds()[-1] == "command_accepted"
    with pytest.raises(ValueError, match="max_pending"):
        CommandInbox(rules, events, max_pending=0)


def test_inbox_logs_rejections_on_the_edge(
    rules: CommandRules, caplog: pytest.LogCaptureFixture
) -> None:
    inbox = CommandInbox(rules, Events())
    with caplog.at_level(logging.DEBUG, logger="apc_gateway.runtime.commands"):
        for _ in range(5):
            inbox.receive("nope", b"{}")
        inbox.receive("reset_covariance", b"{}")
        inbox.receive("nope", b"{}")
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2  # first of each run of rejections; the rest at DEBUG
    assert sum(r.levelno == logging.DEBUG for r in caplog.records) == 4


def test_outcome_events(rules: CommandRules) -> None:
    events = Events()
    inbox = CommandInbox(rules, events)
    inbox.receive("mode", b'{"mode": "AUTO", "id": "x"}', "src")
    (accepted,) = inbox.drain()
    inbox.applied(accepted, "mode is AUTO")
    inbox.not_applied(accepted, "AUTO refused: inputs are bad")
    applied, failed = events.items[1:]
    assert applied["kind"] == "command_applied" and applied["detail"] == "mode is AUTO"
    assert applied["source"] == "src" and applied["id"] == "x"
    assert failed["kind"] == "command_not_applied" and failed["severity"] == "warning"
    assert failed["reason"] == "AUTO refused: inputs are bad"


# --------------------------------------------------------------------------------------
# setpoint precedence
# --------------------------------------------------------------------------------------
def test_setpoint_overrides_hold_until_the_register_changes() -> None:
    ov = SetpointOverrides()
    assert ov.register_in_charge("y1", 5.0)  # nothing held
    ov.hold("y1")
    assert ov.held == {"y1"}
    assert not ov.register_in_charge("y1", 5.0)  # the reference: the register's value now
    assert not ov.register_in_charge("y1", 5.0)
    assert ov.register_in_charge("y2", 1.0)  # other outputs are unaffected
    assert ov.register_in_charge("y1", 5.5)  # the register changed: in charge again
    assert ov.held == frozenset()
    assert ov.register_in_charge("y1", 5.5)
    ov.hold("y1")
    ov.hold("y1")  # a second command restarts the hold
    assert not ov.register_in_charge("y1", 5.5)


# --------------------------------------------------------------------------------------
# a control loop applying commands (recording sink, fake PLC, manual cycles)
# --------------------------------------------------------------------------------------
class RecordingSink:
    dropped = 0

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self.registered: dict[str, CommandCallback | None] = {}

    def register_loop(
        self, loop: str, state: StateProvider, on_command: CommandCallback | None = None
    ) -> None:
        self.registered[loop] = on_command

    def unregister_loop(self, loop: str) -> None:
        self.registered.pop(loop, None)

    def publish_telemetry(self, loop: str, record: Mapping[str, Any]) -> None:
        pass

    def publish_event(self, loop: str, event: Mapping[str, Any]) -> None:
        self.events.append(dict(event))

    def close(self) -> None:
        pass

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.events]

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["kind"] == kind]


class FakePlc:
    """Registers of a quadruple-tank PLC; outputs jitter so they never look frozen."""

    def __init__(self, plan: SignalPlan) -> None:
        self.plan = plan
        self.values: dict[str, float] = {
            "y1": 5.48,
            "y2": 3.67,
            "y1:sp": 5.48,
            "y2:sp": 3.67,
            "v1": 2.5,
            "v2": 2.5,
            "v1:applied": 2.5,
            "v2:applied": 2.5,
            ":mode": 0.0,
            ":ack": 0.0,
        }
        self.bad: set[str] = set()
        self.fail = False
        self.t = 0.0
        self.writes: list[dict[str, float]] = []
        self.connected = False

    async def connect(self) -> None:
        self.connected = True

    async def read(self) -> Reading:
        if self.fail:
            raise FieldbusError("unplugged")
        self.t += 1.0
        jitter = 1e-3 if int(self.t) % 2 else -1e-3
        values = {}
        for name in self.plan.reads:
            v = self.values[name] + (jitter if name in self.plan.outputs else 0.0)
            q = Quality.BAD if name in self.bad else Quality.GOOD
            values[name] = SignalValue(v, q)
        return Reading(values, self.t, self.t)

    async def write(self, commands: Mapping[str, float]) -> None:
        self.writes.append(dict(commands))
        for name, value in commands.items():
            self.values[name] = value
            if name in self.plan.applied:
                self.values[self.plan.applied[name]] = value

    async def close(self) -> None:
        self.connected = False


def _loop(enabled: bool = True, **kw: Any) -> tuple[ControlLoop, FakePlc, RecordingSink]:
    cfg = _config(enabled, **kw)
    plc = FakePlc(SignalPlan.from_config(cfg))
    sink = RecordingSink()
    return ControlLoop(cfg, plc, sink, clock=ManualClock()), plc, sink


async def _cycles(loop: ControlLoop, n: int = 1) -> None:
    for _ in range(n):
        await loop.cycle()


async def _registered_callback(loop: ControlLoop, sink: RecordingSink) -> list[Any]:
    """Run the loop (stopped at once) and return what ``run`` passed as ``on_command``."""
    seen: list[Any] = []
    register = sink.register_loop

    def spy(name: str, state: StateProvider, on_command: CommandCallback | None = None) -> None:
        seen.append(on_command)
        register(name, state, on_command)

    sink.register_loop = spy  # type: ignore[method-assign]
    stop = asyncio.Event()
    stop.set()
    await loop.run(stop)
    return seen


async def test_disabled_commands_register_no_callback() -> None:
    loop, _, sink = _loop(enabled=False)
    assert loop.commands is None
    assert await _registered_callback(loop, sink) == [None]


async def test_run_registers_the_inbox_when_enabled() -> None:
    loop, _, sink = _loop()
    assert loop.commands is not None
    assert await _registered_callback(loop, sink) == [loop.commands.receive]


async def test_mode_command_is_applied_at_the_next_cycle_through_the_mode_machine() -> None:
    loop, plc, sink = _loop()
    assert loop.commands is not None
    await _cycles(loop, 2)  # good inputs, MONITOR
    loop.commands.receive("mode", b'{"mode": "AUTO"}', "op")
    assert loop.status.mode is Mode.MONITOR  # queued, not applied yet
    assert sink.kinds()[-1] == "command_accepted"
    await loop.cycle()
    assert loop.status.mode is Mode.AUTO
    change = sink.of("mode_change")[-1]
    assert change["data"]["to"] == "AUTO" and change["severity"] == "info"
    assert sink.of("command_applied")[-1]["data"]["detail"] == "mode is AUTO"
    assert plc.writes[-1][":mode"] == 2.0  # the new mode is shown in the PLC's register
    await _cycles(loop, 3)
    assert loop.status.mode is Mode.AUTO  # the register now agrees: no flip back
    loop.commands.receive("mode", b'{"mode": "AUTO"}')
    await loop.cycle()
    assert "already in AUTO" in sink.of("command_applied")[-1]["data"]["detail"]


async def test_auto_is_refused_while_inputs_are_bad() -> None:
    loop, plc, sink = _loop()
    assert loop.commands is not None
    plc.bad.add("y1")
    await _cycles(loop, 2)
    loop.commands.receive("mode", b'{"mode": "AUTO"}')
    await loop.cycle()
    assert loop.status.mode is Mode.MONITOR
    (refused,) = sink.of("command_not_applied")
    assert refused["data"]["reason"] == "AUTO refused: inputs are bad"
    loop.commands.receive("mode", b'{"mode": "HOLD"}')  # HOLD needs no good inputs
    await loop.cycle()
    assert loop.status.mode is Mode.HOLD


async def test_disallowed_mode_is_rejected_on_arrival() -> None:
    loop, _, sink = _loop(allowed=["MONITOR", "HOLD"])
    assert loop.commands is not None
    await loop.cycle()
    loop.commands.receive("mode", b'{"mode": "AUTO"}')
    assert sink.kinds()[-1] == "command_rejected"
    assert "not allowed" in sink.events[-1]["data"]["reason"]
    await loop.cycle()
    assert loop.status.mode is Mode.MONITOR and not sink.of("command_applied")


async def test_setpoint_command_holds_until_the_plc_register_changes() -> None:
    loop, plc, sink = _loop()
    assert loop.commands is not None
    await _cycles(loop, 2)
    assert loop.status.ysp["y1"] == pytest.approx(5.48)
    loop.commands.receive("setpoint", b'{"output": "y1", "value": 6.0}')
    await loop.cycle()
    assert loop.status.ysp == {"y1": 6.0, "y2": pytest.approx(3.67)}
    assert "5.48 -> 6" in sink.of("command_applied")[-1]["data"]["detail"]
    await _cycles(loop, 3)  # the register still says 5.48: the command's value holds
    assert loop.status.ysp["y1"] == 6.0
    plc.values["y1:sp"] = 7.0  # the HMI writes a new setpoint
    await loop.cycle()
    assert loop.status.ysp["y1"] == 7.0
    plc.values["y1:sp"] = 5.48  # and back: the register stays in charge
    await loop.cycle()
    assert loop.status.ysp["y1"] == pytest.approx(5.48)


async def test_setpoint_command_during_a_register_write_wins() -> None:
    loop, plc, _ = _loop()
    assert loop.commands is not None
    await loop.cycle()
    loop.commands.receive("setpoint", b'{"output": "y2", "value": 4.0}')
    plc.values["y2:sp"] = 8.0  # written between the same two cycles
    await _cycles(loop, 2)
    assert loop.status.ysp["y2"] == 4.0


async def test_reset_covariance_command() -> None:
    loop, _, sink = _loop()
    assert loop.commands is not None
    loop.commands.receive("reset_covariance", b"{}")
    await loop.cycle()  # before the first good cycle there is no controller yet
    assert "no controller yet" in sink.of("command_not_applied")[-1]["data"]["reason"]
    await loop.cycle()
    assert loop.controller is not None
    resets = loop.controller.diagnostics.resets
    loop.commands.receive("reset_covariance", b'{"id": "r1"}')
    await loop.cycle()
    assert loop.controller.diagnostics.resets == resets + 1
    assert sink.of("command_applied")[-1]["data"]["id"] == "r1"
    assert any(e["data"].get("cause") == "request" for e in sink.of("covariance_reset"))


async def test_commands_apply_during_communication_loss() -> None:
    loop, plc, _ = _loop()
    assert loop.commands is not None
    await loop.cycle()
    plc.fail = True
    await loop.cycle()
    loop.commands.receive("mode", b'{"mode": "AUTO"}')
    loop.commands.receive("setpoint", b'{"output": "y1", "value": 3.0}')
    await loop.cycle()
    assert loop.status.mode is Mode.MONITOR  # AUTO needs good inputs
    assert loop.status.ysp["y1"] == 3.0  # the setpoint is taken; used once data is back
