"""The fleet on loopback: one router, two gateway processes as its clients, one console.

``apc-gateway router`` runs in its own process; two ``apc-gateway run`` processes (one loop
each, different sites, each against its own emulator process) open their telemetry as
Zenoh clients of it; a listener (the library behind ``tail`` and ``status``) and the
``tail`` command, also clients of the router, see both loops: liveliness, telemetry,
state queries. The router is then killed and started again: both gateways reconnect by
themselves and the loops, in AUTO, stay in AUTO.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import CONFIGS, free_port

from apc_gateway.telemetry.zenoh_sink import ZenohListener, ZenohSettings

pytestmark = pytest.mark.timeout(180)

SPEED = 20.0


def _control(port: int, command: dict) -> dict:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((json.dumps(command) + "\n").encode())
        return json.loads(s.makefile().readline())


def _wait(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _router(port: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "apc_gateway.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _emulator(modbus: int, control: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "plant_emulators", "quadtank"),
            *("--modbus", f"127.0.0.1:{modbus}", "--control", f"127.0.0.1:{control}"),
            *("--speed", str(SPEED), "--noise", "0.002"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    end = time.monotonic() + 20
    while time.monotonic() < end:
        if proc.stdout.readline().startswith("ready"):
            return proc
    proc.kill()
    raise AssertionError("the emulator did not start")


def _loop_file(tmp_path: Path, site: str, modbus: int, router: int) -> Path:
    text = (CONFIGS / "quadtank-modbus.toml").read_text()
    text = text.replace('site = "lab"', f'site = "{site}"').replace(
        "port = 5020", f"port = {modbus}"
    )
    text = text.replace(
        'mode = "peer"\nlisten = ["tcp/127.0.0.1:7447"]',
        f'mode = "client"\nconnect = ["tcp/127.0.0.1:{router}"]\nlisten = []',
    )
    assert f"tcp/127.0.0.1:{router}" in text
    path = tmp_path / f"{site}.toml"
    path.write_text(text)
    return path


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_two_gateways_behind_one_router_are_seen_by_one_console(tmp_path: Path) -> None:
    rport = free_port()
    procs: list[subprocess.Popen[str]] = []
    router = _router(rport)
    procs.append(router)
    listener = None
    try:
        settings = ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{rport}",), listen=())
        emulators = []
        gateways: list[subprocess.Popen[str]] = []
        for site in ("north", "south"):
            modbus, control = free_port(), free_port()
            procs.append(_emulator(modbus, control))
            emulators.append(control)
            cfg = _loop_file(tmp_path, site, modbus, rport)
            if site == "north":  # the router must be up before a client session opens
                _wait(lambda: _can_open(settings), 20, "the router")
            gateway = subprocess.Popen(
                [
                    *(sys.executable, "-m", "apc_gateway.cli", "run", str(cfg)),
                    *("--speed", str(SPEED), "--state-dir", str(tmp_path / site)),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            procs.append(gateway)
            gateways.append(gateway)
        lock = threading.Lock()
        alive: dict[tuple[str, str], bool] = {}
        seqs: dict[tuple[str, str], list[int]] = {}

        def on_record(stream: str, site: str, loop: str, payload: bytes) -> None:
            if stream == "telemetry":
                with lock:
                    seqs.setdefault((site, loop), []).append(json.loads(payload)["seq"])

        def on_alive(site: str, loop: str, up: bool) -> None:
            with lock:
                alive[(site, loop)] = up

        listener = ZenohListener(settings, on_record, on_alive)
        both = {("north", "quadtank"), ("south", "quadtank")}

        def seen() -> bool:
            with lock:
                return all(alive.get(k) for k in both) and all(
                    len(seqs.get(k, [])) > 5 for k in both
                )

        _wait(seen, 60, "both loops' liveliness and telemetry through the router")
        for site in ("north", "south"):
            state = listener.get_state(site, "quadtank", timeout=5.0)
            assert state["site"] == site and state["loop"] == "quadtank"
        for control in emulators:  # the HMI asks for AUTO on both plants
            _control(control, {"write": {"mode_request": 2}})
        _wait(
            lambda: all(
                listener.get_state(s, "quadtank", timeout=5.0)["mode"] == "AUTO"
                for s in ("north", "south")
            ),
            30,
            "AUTO on both loops",
        )
        tail = subprocess.run(
            [
                *(sys.executable, "-m", "apc_gateway.cli", "tail"),
                *("--connect", f"tcp/127.0.0.1:{rport}", "--count", "12", "--duration", "20"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert tail.returncode == 0, tail.stderr[-2000:]
        assert "north" in tail.stdout and "south" in tail.stdout

        # the router goes away and comes back: the gateways reconnect on their own
        _stop(router)
        _wait(lambda: not any(alive.get(k) for k in both), 30, "the tokens to go with it")
        router = _router(rport)
        procs.append(router)
        with lock:
            counts = {k: len(v) for k, v in seqs.items()}
        _wait(
            lambda: seen() and all(len(seqs[k]) > counts[k] + 5 for k in both),
            60,
            "both loops back through the restarted router",
        )
        for site in ("north", "south"):  # telemetry never decides the mode
            assert listener.get_state(site, "quadtank", timeout=5.0)["mode"] == "AUTO"
        for gw in gateways:  # still running: a router outage is no gateway fault
            assert gw.poll() is None, gw.stderr.read() if gw.stderr else ""
    finally:
        if listener is not None:
            listener.close()
        for proc in reversed(procs):
            _stop(proc)


def _can_open(settings: ZenohSettings) -> bool:
    try:
        with ZenohListener(settings, lambda *a: None):
            return True
    except Exception:
        return False


def test_router_refuses_bad_endpoints_and_a_taken_port(capsys: pytest.CaptureFixture[str]) -> None:
    from apc_gateway.cli import main
    from apc_gateway.telemetry.router import RouterSettings, ZenohRouter
    from apc_gateway.telemetry.zenoh_sink import TelemetryError

    assert main(["router", "--listen", "nowhere"]) == 2
    assert "invalid zenoh listen endpoint 'nowhere'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not 'tcp/x:1'"):
        RouterSettings(listen="tcp/x:1")  # type: ignore[arg-type]
    port = free_port()
    with ZenohRouter(RouterSettings(listen=(f"tcp/127.0.0.1:{port}",))) as router:
        assert router.zid
        with pytest.raises(TelemetryError, match="cannot open the zenoh router"):
            ZenohRouter(RouterSettings(listen=(f"tcp/127.0.0.1:{port}",)))
        assert main(["router", "--listen", f"tcp/127.0.0.1:{port}"]) == 1
