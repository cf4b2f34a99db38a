"""The gateway as operators run it: processes, signals, several loops in one service."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import CONFIGS, emulator, free_port, loop_config, plant_time, until

from apc_gateway.app import LoopSpec, run_service

SPEED = 40.0


def _control(port: int, command: dict) -> dict:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((json.dumps(command) + "\n").encode())
        return json.loads(s.makefile().readline())


def _wait_line(proc: subprocess.Popen, prefix: str, timeout: float) -> str:
    end = time.monotonic() + timeout
    assert proc.stdout is not None
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if line.startswith(prefix):
            return line
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no line starting with {prefix!r}")


def _wait(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def emulator_process():
    modbus, control = free_port(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plant_emulators",
            "quadtank",
            "--modbus",
            f"127.0.0.1:{modbus}",
            "--control",
            f"127.0.0.1:{control}",
            "--speed",
            str(SPEED),
            "--noise",
            "0.002",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        _wait_line(proc, "ready", 20)
        yield modbus, control
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _run_gateway(cfg: Path, state: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "apc_gateway.cli", "run", str(cfg)),
            *("--speed", str(SPEED), "--state-dir", str(state)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _tank_file(tmp_path: Path, modbus: int, extra: str = "") -> Path:
    text = (CONFIGS / "quadtank-modbus.toml").read_text()
    text = text.replace("port = 5020", f"port = {modbus}").replace(
        'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_port()}"]'
    )
    cfg = tmp_path / "tank.toml"
    cfg.write_text(text + extra)
    return cfg


def _auto_then_sigterm(gw: subprocess.Popen[str], control: int) -> dict:
    """Put the loop in AUTO, let it pump, SIGTERM it; return the values before the stop."""

    def status() -> dict:
        return _control(control, {"status": True})["status"]

    try:
        # the emulator is shared by the module's tests: wait for *this* gateway's heartbeat
        # to move twice (a previous gateway's last value stays in the register)
        beats = {status()["values"]["heartbeat"]}
        _wait(
            lambda: beats.add(status()["values"]["heartbeat"]) or len(beats) >= 3,
            20,
            "this gateway's heartbeat",
        )
        _control(control, {"write": {"mode_request": 2}})
        t0 = status()["plant_time"]
        _wait(lambda: status()["plant_time"] > t0 + 60, 20, "some cycles in AUTO")
        values = _control(control, {"status": True})["status"]["values"]
        assert values["mode_request"] == 2
        assert values["v1"] > 0.5  # the controller is pumping
        gw.send_signal(signal.SIGTERM)
        assert gw.wait(timeout=20) == 0
    finally:
        if gw.poll() is None:
            gw.kill()
            gw.wait()
    return values


def test_sigterm_hands_the_loop_back_persists_and_exits_0(emulator_process, tmp_path):
    modbus, control = emulator_process
    state = tmp_path / "state" / "nested"  # created by the gateway (mode 0700)
    gw = _run_gateway(_tank_file(tmp_path, modbus), state)
    before = _auto_then_sigterm(gw, control)
    err = gw.stderr.read() if gw.stderr else ""
    assert "Traceback" not in err
    assert "stop: wrote mode = 1" in err  # the hand-back code (MANUAL), nothing else
    status = _control(control, {"status": True})["status"]
    values = status["values"]
    assert values["mode_request"] == 1  # MANUAL: the PLC and its operator own the outputs
    assert values["v1"] > 0.5 and values["v2"] > 0.5  # the pumps keep running
    assert abs(values["v1"] - before["v1"]) < 1.0
    time.sleep(3.5)  # past the emulator's 2 s heartbeat timeout: MANUAL never sheds
    status = _control(control, {"status": True})["status"]
    assert not status["fallback_active"]
    assert status["values"]["v1_applied"] == status["values"]["v1"] > 0.5
    saved = json.loads((state / "quadtank.json").read_text())
    assert saved["format"] == "apc-gateway/state/1" and saved["loop"] == "quadtank"
    assert oct((state / "quadtank.json").stat().st_mode & 0o777) == "0o600"
    assert oct(state.stat().st_mode & 0o777) == "0o700"


def test_configured_shutdown_outputs_are_written_on_stop(emulator_process, tmp_path):
    modbus, control = emulator_process
    text = _tank_file(tmp_path, modbus).read_text()
    text = text.replace("safe = 0.0\ninitial = 2.5", "safe = 0.0\nshutdown = 1.0\ninitial = 2.5")
    text = text.replace('on_stop = "MANUAL"', 'on_stop = "MONITOR"')
    cfg = tmp_path / "tank.toml"
    cfg.write_text(text)
    gw = _run_gateway(cfg, tmp_path / "state")
    _auto_then_sigterm(gw, control)
    err = gw.stderr.read() if gw.stderr else ""
    assert "stop: wrote v1 = 1, v2 = 1, mode = 0" in err, err[-2000:]
    values = _control(control, {"status": True})["status"]["values"]
    assert (values["v1"], values["v2"], values["mode_request"]) == (1.0, 1.0, 0)


async def test_a_dead_plant_does_not_stop_the_other_loop(tmp_path):
    async with emulator(speed=SPEED) as emu:
        good = loop_config("quadtank-modbus.toml", emu)
        dead = good.model_copy(
            update={
                "name": "deadtank",
                "plant": good.plant.model_copy(update={"port": free_port()}),  # nobody there
            }
        )
        stop = asyncio.Event()
        loops = []
        task = asyncio.create_task(
            run_service(
                [LoopSpec(good, tmp_path / "a.toml"), LoopSpec(dead, tmp_path / "b.toml")],
                stop=stop,
                speed=SPEED,
                telemetry=False,
                loops_out=loops,
            )
        )
        try:
            await until(lambda: len(loops) == 2 and loops[0].status.cycles > 3, 10, "cycles")
            emu.runner.write("mode_request", 2)
            emu.runner.write("y1_sp", 6.0)
            t0 = plant_time(emu)
            await until(lambda: plant_time(emu) > t0 + 60, 10, "60 s of control")
            by_name = {lp.name: lp for lp in loops}
            assert by_name["quadtank"].status.mode.name == "AUTO"
            assert abs(emu.runner.read("y1") - 6.0) < 0.2
            dead_loop = by_name["deadtank"]
            assert dead_loop.status.cycles > 20  # it keeps cycling, on its own schedule
            assert not dead_loop.status.comm_ok
            assert "comm" in dead_loop.faults.active
        finally:
            stop.set()
            await asyncio.wait_for(task, 10)
    assert not task.exception()
