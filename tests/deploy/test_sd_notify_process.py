"""The real sd_notify protocol: `apc-gateway run` as systemd runs it, against the emulator.

The test is the service manager: it binds an AF_UNIX datagram socket in the abstract
namespace, starts the gateway with NOTIFY_SOCKET and WATCHDOG_USEC (1 s) pointing at it
against a Modbus port where nothing listens yet, then starts the tank emulator (a
subprocess at --speed 20) on that port, silences it through its control socket and lets
it answer again, and stops the gateway with SIGTERM.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from notify_support import NotifyListener, control, free_port, stop_process

ROOT = Path(__file__).resolve().parents[2]
SPEED = 20  # the tank loop's 1 s period is 50 ms of wall time
WATCHDOG_S = 1.0  # window: 0.5 s


@pytest.fixture
def listener():
    n = NotifyListener()
    try:
        yield n
    finally:
        n.close()


def test_ready_watchdog_status_stopping_over_the_notify_socket(listener, tmp_path):
    modbus, ctl, zenoh = free_port(), free_port(), free_port()
    text = (ROOT / "configs" / "quadtank-modbus.toml").read_text()
    text = text.replace("port = 5020", f"port = {modbus}").replace(
        'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{zenoh}"]'
    )
    cfg = tmp_path / "tank.toml"
    cfg.write_text(text)
    state = tmp_path / "state"
    state.mkdir()
    env = dict(
        os.environ,
        NOTIFY_SOCKET=listener.address,
        WATCHDOG_USEC=str(int(WATCHDOG_S * 1e6)),
        PYTHONUNBUFFERED="1",
    )
    env.pop("WATCHDOG_PID", None)
    log = (tmp_path / "gateway.log").open("w")  # a file, never a pipe nobody reads
    gw = emu = None
    try:
        gw = subprocess.Popen(
            [
                *(sys.executable, "-m", "apc_gateway.cli", "run", str(cfg)),
                *("--speed", str(SPEED), "--state-dir", str(state)),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
        # 1. Nothing listens on the Modbus port: cycles run (their STATUS says so), no READY.
        _, status = listener.wait_for("STATUS", contains="read failed", timeout=20)
        assert "quadtank MONITOR" in status
        time.sleep(0.75)  # 15 more cycles
        assert listener.with_key("READY") == []
        assert listener.with_key("WATCHDOG") == []

        # 2. The plant starts answering: READY=1 after its first good cycle.
        emu = subprocess.Popen(
            [
                *(sys.executable, "-m", "plant_emulators", "quadtank"),
                *("--modbus", f"127.0.0.1:{modbus}", "--control", f"127.0.0.1:{ctl}"),
                *("--speed", str(SPEED), "--noise", "0.002"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        assert emu.stdout is not None
        assert emu.stdout.readline().startswith("ready"), "the emulator did not start"
        t_emu = time.monotonic()
        t_ready, _ = listener.wait_for("READY", timeout=10)
        assert t_ready > t_emu
        ready_msg = next(m for t, m in listener.messages if "READY" in m)
        assert ready_msg["READY"] == "1" and "quadtank MONITOR ok" in ready_msg["STATUS"]

        # 3. Healthy: WATCHDOG=1 about twice per watchdog interval, from the loop itself.
        control(ctl, {"write": {"mode_request": 2}})  # an operator asks for AUTO
        listener.wait_for("STATUS", contains="quadtank AUTO ok", since=t_ready, timeout=5)
        time.sleep(1.6)
        beats = [t for t, v in listener.with_key("WATCHDOG", t_ready) if v == "1"]
        assert len(beats) >= 3, beats
        gaps = [b - a for a, b in itertools.pairwise(beats)]
        assert min(gaps) >= 0.45 * WATCHDOG_S, gaps  # rate-limited
        assert max(gaps) < WATCHDOG_S, gaps  # systemd would never time out

        # 4. The plant goes silent: reads time out (overruns), the watchdog stops.
        assert control(ctl, {"fault": "silence"})["ok"]
        t_silence = time.monotonic()
        _, status = listener.wait_for("STATUS", contains="HOLD", since=t_silence, timeout=5)
        assert "read failed" in status
        time.sleep(max(0.0, t_silence + 0.6 * WATCHDOG_S - time.monotonic()))  # last window
        t_quiet = time.monotonic()
        time.sleep(2.5 * WATCHDOG_S)
        assert listener.with_key("WATCHDOG", t_quiet) == []  # systemd would fire

        # 5. The plant answers again: the watchdog resumes (no new READY).
        assert control(ctl, {"clear": "all"})["ok"]
        t_clear = time.monotonic()
        listener.wait_for("WATCHDOG", since=t_clear, timeout=6)
        assert len(listener.with_key("READY")) == 1

        # 6. SIGTERM: STOPPING=1 before the shutdown, then exit code 0.
        t_term = time.monotonic()
        gw.send_signal(signal.SIGTERM)
        listener.wait_for("STOPPING", since=t_term, timeout=5)
        assert gw.wait(timeout=20) == 0
        assert listener.with_key("WATCHDOG", listener.wait_for("STOPPING", timeout=1)[0]) == []
    finally:
        stop_process(gw)
        stop_process(emu)
        log.close()
    err = (tmp_path / "gateway.log").read_text()
    assert "Traceback" not in err, err[-3000:]
    assert "stop: wrote mode = 1" in err  # handed back to the PLC (MANUAL), pumps untouched
    with contextlib.suppress(FileNotFoundError):
        assert oct((state / "quadtank.json").stat().st_mode & 0o777) == "0o600"
