"""``apc-gateway cmd``/``status``/``events`` against a running gateway and emulator (real
Modbus TCP, real Zenoh on 127.0.0.1, free ports)."""

from __future__ import annotations

import asyncio
import json
import logging

import pytest
from conftest import emulator, free_port, gateway, loop_config, plant_time, until

from apc_gateway.cli import main
from apc_gateway.config.models import CommandsConfig

SPEED = 20.0


async def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    # in a thread: the gateway's queryables are served by this test's asyncio loop
    code = await asyncio.to_thread(main, list(argv))
    out, err = capsys.readouterr()
    return code, out, err


async def test_cmd_status_and_events_against_a_running_gateway(capsys, caplog, tmp_path):
    zport = free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    caplog.set_level(logging.INFO, logger="apc_gateway.audit")
    async with emulator(speed=SPEED) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu, zenoh_port=zport)
        cfg = cfg.model_copy(
            update={
                "telemetry": cfg.telemetry.model_copy(
                    update={"commands": CommandsConfig(enabled=True)}
                )
            }
        )
        async with gateway(
            cfg, speed=SPEED, clock_source=lambda: plant_time(emu), state_dir=tmp_path
        ) as gw:
            await until(lambda: len(gw.trace.t) > 3 and gw.loop.status.inputs_good, 10, "cycles")
            # status prints the state: mode, CV/MV with limits, model health
            code, out, err = await _cli(capsys, "status", "lab/quadtank", "--connect", ep)
            assert code == 0, err
            assert out.startswith("lab/quadtank  MONITOR  comm ok  inputs good")
            assert "y1" in out and "[0.5, 9.5]" in out and "v1" in out and "1/s" in out
            assert "model: prediction error" in out and "commands: enabled" in out
            code, out, _ = await _cli(capsys, "status", "lab/*", "--connect", ep, "--json")
            (state,) = json.loads(out)
            assert state["site"] == "lab" and state["state"]["mode"] == "MONITOR"
            assert state["state"]["u"]["v1"] == pytest.approx(2.5, abs=0.01)  # read-back

            # bad inputs: AUTO is refused, with the loop's reason
            emu.runner.inject("nan:y1")
            await until(lambda: not gw.loop.status.inputs_good, 10, "bad inputs")
            code, out, err = await _cli(
                capsys, "cmd", "lab/quadtank", "mode", "AUTO", "--connect", ep
            )
            assert code == 1, (out, err)
            assert "REFUSED: AUTO refused: inputs are bad" in err
            assert gw.loop.status.mode.name == "MONITOR"

            emu.runner.clear("all")
            await until(lambda: gw.loop.status.inputs_good, 10, "good inputs")
            code, out, err = await _cli(
                capsys, "cmd", "lab/quadtank", "mode", "auto", "--connect", ep, "--user", "ann"
            )
            assert code == 0, err
            assert "mode AUTO: applied: mode is AUTO" in out
            assert gw.loop.status.mode.name == "AUTO"

            code, out, err = await _cli(
                capsys, "cmd", "lab/quadtank", "setpoint", "y1", "6.0", "--connect", ep
            )
            assert code == 0 and "applied: setpoint y1 5.48" in out and "-> 6 (until" in out, err
            code, out, err = await _cli(
                capsys, "cmd", "lab/quadtank", "setpoint", "y1", "99", "--connect", ep, "--json"
            )
            assert code == 1
            result = json.loads(out)
            assert result["outcome"] == "rejected"
            assert result["reason"] == "value 99 is outside the setpoint range [0.5, 9.5] of y1"
            assert gw.loop.setpoints.as_dict()["y1"] == 6.0
            code, out, err = await _cli(capsys, "cmd", "lab/quadtank", "ack", "--connect", ep)
            assert code == 0 and "released: none" in out, err
            code, out, err = await _cli(
                capsys, "cmd", "lab/quadtank", "reset-covariance", "--connect", ep
            )
            assert code == 0 and "covariance reset requested" in out, err

            # a late console still sees the recent events (replay from the gateway)
            code, out, err = await _cli(capsys, "events", "lab/quadtank", "--connect", ep)
            assert code == 0, err
            assert "mode_change: mode MONITOR -> AUTO" in out and "[ann via zenoh session" in out
            assert "command_rejected" in out

            # no such loop on a running fabric: exit 2, a message
            code, out, err = await _cli(
                capsys, "cmd", "lab/nosuch", "mode", "AUTO", "--connect", ep, "--timeout", "0.5"
            )
            assert code == 2 and "no gateway answers for lab/nosuch" in err
            code, out, err = await _cli(
                capsys, "status", "lab/nosuch", "--connect", ep, "--timeout", "0.3"
            )
            assert code == 2 and "no gateway answered for lab/nosuch" in err
    # the audit trail: one structured record per operator change and refusal
    audit = [
        json.loads(r.getMessage()[len("AUDIT ") :])
        for r in caplog.records
        if r.name == "apc_gateway.audit"
    ]
    sp = next(a for a in audit if a["kind"] == "setpoint_change" and a["new"] == 6.0)
    assert sp["old"] == pytest.approx(5.48, abs=0.01) and sp["what"] == "setpoint y1"
    assert " via zenoh session " in sp["who"]
    refused = next(a for a in audit if a["kind"] == "command_rejected")
    assert refused["outcome"] == "refused" and "outside the setpoint range" in refused["reason"]
    mode = next(a for a in audit if a["kind"] == "mode_change" and a["new"] == "AUTO")
    assert mode["old"] == "MONITOR" and mode["who"].startswith("ann via zenoh session ")
    not_applied = next(a for a in audit if a["kind"] == "command_not_applied")
    assert not_applied["reason"] == "AUTO refused: inputs are bad"


def test_cmd_and_status_exit_2_when_no_gateway_answers(capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody listens
    assert main(["cmd", "lab/quadtank", "mode", "AUTO", "--connect", ep]) == 2
    err = capsys.readouterr().err
    assert err.startswith("apc-gateway cmd: cannot reach a gateway:") and "Traceback" not in err
    assert main(["status", "--connect", ep]) == 2
    assert "apc-gateway status: cannot reach a gateway" in capsys.readouterr().err
    assert main(["cmd", "lab", "mode", "AUTO"]) == 2
    assert "expected SITE/LOOP" in capsys.readouterr().err
    assert main(["cmd", "lab/tank", "mode", "RUN"]) == 2
    assert "expected AUTO, MANUAL, HOLD, MONITOR or TEST" in capsys.readouterr().err
    assert main(["cmd", "lab/tank", "setpoint", "y1"]) == 2
    assert "usage: cmd SITE/LOOP setpoint NAME VALUE" in capsys.readouterr().err
    assert main(["status", "--config", "/nonexistent.json5"]) == 2
    assert "--config /nonexistent.json5: no such file" in capsys.readouterr().err
