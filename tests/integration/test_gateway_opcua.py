"""The gateway against the emulated plants over real OPC UA (asyncua server and client).

The shipped OPC UA loop files, pointed at emulators on 127.0.0.1 with free ports: the
tank tracks setpoint steps, the drone flies waypoints, a server restart is survived, and
the secure file connects with its certificate and user, while wrong passwords, untrusted
server certificates and unsecured endpoints are refused with a clear fault, without a
crash. Telemetry is off (the Modbus tests cover it); states go to ``tmp_path``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import shutil
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import pytest_asyncio
from conftest import CONFIGS, free_port, gateway, plant_time, until
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from apc_gateway.certs import create_client_certificate
from apc_gateway.config import LoopConfig, load_loop_config
from apc_gateway.control import overshoot
from plant_emulators.models.drone import DRONE_SAMPLE_TIME
from plant_emulators.servers.certs import make_self_signed_certificate
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.opcua_server import OpcUaSecurity as ServerSecurity
from plant_emulators.servers.opcua_server import application_uri_for
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

pytestmark = pytest.mark.asyncio(loop_scope="module")

TANK_SPEED = 20.0  # OPC UA server, plant and gateway share one event loop here
DRONE_SPEED = 5.0  # a 13 ms wall period: robust on a loaded machine
PASSWORD = "tank-Op3rator"
ADAPTER_LOG = "apc_gateway.fieldbus.opcua"


@contextlib.asynccontextmanager
async def opcua_emulator(
    plant: str = "quadtank",
    *,
    speed: float,
    port: int = 0,
    noise: float = 0.002,
    security: ServerSecurity | None = None,
) -> AsyncIterator[PlantEmulator]:
    # a generous PLC watchdog: a loaded CI machine must not turn a slow cycle into pumps off
    runner = PlantRunner(
        make_plant(plant), speed=speed, noise_std=noise, seed=1, heartbeat_timeout=10.0
    )
    endpoint = f"opc.tcp://127.0.0.1:{port}/apc/{plant}"
    async with PlantEmulator(runner, opcua=endpoint, opcua_security=security) as emu:
        yield emu


def opcua_config(name: str, emu: PlantEmulator, **plant: Any) -> LoopConfig:
    """A shipped loop file pointed at ``emu`` (telemetry off); ``plant`` updates [plant]."""
    base = load_loop_config(CONFIGS / name)
    p = base.plant.model_copy(update={"endpoint": emu.opcua_endpoint, **plant})
    telemetry = base.telemetry.model_copy(update={"enabled": False})
    return base.model_copy(update={"plant": p, "telemetry": telemetry})


def _window(trace, t0, t1):
    return [i for i, t in enumerate(trace.t) if t0 <= t < t1]


# ------------------------------------------------------------------------ tracking
async def test_tank_tracks_setpoint_steps_over_opcua(tmp_path):
    async with opcua_emulator(speed=TANK_SPEED) as emu:
        cfg = opcua_config("quadtank-opcua.toml", emu)
        async with gateway(
            cfg, speed=TANK_SPEED, clock_source=lambda: plant_time(emu), state_dir=tmp_path
        ) as gw:
            runner = emu.runner
            await until(lambda: len(gw.trace.t) > 2, 10, "first cycles")
            await until(lambda: plant_time(emu) > 5, 10, "plant time 5 s")
            runner.write("mode_request", 2)  # the HMI asks for AUTO
            await until(lambda: plant_time(emu) > 10, 10, "plant time 10 s")
            runner.write("y1_sp", 6.5)
            await until(lambda: plant_time(emu) > 110, 20, "plant time 110 s")
            runner.write("y2_sp", 4.5)
            await until(lambda: plant_time(emu) > 210, 20, "plant time 210 s")
        trace = gw.trace
    modes = [s["mode"] for s in trace.status]
    assert "AUTO" in modes and modes[-1] == "AUTO"
    assert all(s["comm_ok"] for s in trace.status)
    assert trace.status[-1]["quality"] == {"y1": "GOOD", "y2": "GOOD"}
    y = np.array([[s["y"]["y1"], s["y"]["y2"]] for s in trace.status])
    for out, (t_step, t_end, y0, target) in {
        0: (10, 110, 5.48, 6.5),
        1: (110, 210, 3.67, 4.5),
    }.items():
        win = _window(trace, t_step + 1, t_end)
        tail = _window(trace, t_end - 10, t_end)
        assert np.max(np.abs(y[tail, out] - target)) < 0.2
        assert overshoot(y[win, out], y0, target) < 15.0
    win = _window(trace, 11, 110)
    assert np.max(np.abs(y[win, 1] - 3.67)) < 0.3


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def drone_emu() -> AsyncIterator[PlantEmulator]:
    async with opcua_emulator("drone", speed=DRONE_SPEED, noise=0.0) as emu:
        yield emu


async def test_drone_flies_four_waypoints_over_opcua(drone_emu, tmp_path):
    emu = drone_emu
    waypoints = [
        (1.0, 1.0, 1.0, 0.5),
        (2.0, -1.0, 1.5, 0.0),
        (0.0, 0.0, 0.5, -0.5),
        (-1.0, 2.0, 1.0, 1.0),
    ]
    cfg = opcua_config("drone-opcua.toml", emu)
    assert cfg.period_s == DRONE_SAMPLE_TIME
    async with gateway(
        cfg, speed=DRONE_SPEED, clock_source=lambda: plant_time(emu), state_dir=tmp_path
    ) as gw:
        runner = emu.runner
        await until(lambda: len(gw.trace.t) > 5, 10, "first cycles")
        runner.write("mode_request", 2)
        reached = []
        for wp in waypoints:
            t0 = plant_time(emu)
            runner.write_many(dict(zip(("x_sp", "y_sp", "z_sp", "yaw_sp"), wp, strict=True)))
            await until(lambda t0=t0: plant_time(emu) > t0 + 10.0, 20, "10 s of flight")
            reached.append(tuple(gw.trace.status[-1]["y"][k] for k in ("x", "y", "z", "yaw")))
        trace = gw.trace
        runner.write_many({"x_sp": 0.0, "y_sp": 0.0, "z_sp": 0.0, "yaw_sp": 0.0})
    for wp, pos in zip(waypoints, reached, strict=True):
        np.testing.assert_allclose(pos, wp, atol=0.02)
    for s in trace.status:
        assert all(abs(v) <= 1.0 for v in s["u"].values())
    # 66 ms of plant time is 6.6 ms of wall time: every cycle read over OPC UA
    assert sum(not s["comm_ok"] for s in trace.status) == 0


# -------------------------------------------------------------------- server restart
async def test_server_restart_goes_to_hold_then_monitor_and_resumes_on_request(tmp_path):
    port = free_port()
    first = opcua_emulator(speed=TANK_SPEED, port=port)
    emu = await first.__aenter__()
    try:
        cfg = opcua_config(
            "quadtank-opcua.toml",
            emu,
            timeout_s=0.1,
            reconnect_initial_s=0.01,
            reconnect_max_s=0.02,
        )
        current = {"emu": emu}
        async with gateway(
            cfg,
            speed=TANK_SPEED,
            clock_source=lambda: plant_time(current["emu"]),
            state_dir=tmp_path,
        ) as gw:
            await until(lambda: len(gw.trace.t) > 2, 10, "first cycles")
            emu.runner.write("mode_request", 2)
            await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO")
            emu.runner.write("y1_sp", 6.0)
            await asyncio.sleep(0.5)
            await first.__aexit__(None, None, None)  # the PLC goes away
            await until(lambda: gw.loop.status.mode.name == "HOLD", 5, "HOLD after the loss")
            assert "comm" in gw.loop.faults.active
            await asyncio.sleep(0.3)  # stays down for a while (12 periods)
            second = opcua_emulator(speed=TANK_SPEED, port=port)
            emu2 = await second.__aenter__()
            current["emu"] = emu2
            back = asyncio.get_running_loop().time()
            try:
                await until(lambda: gw.trace.status[-1]["comm_ok"], 5, "reconnection")
                reconnected = next(
                    w
                    for w, s in zip(gw.trace.wall, gw.trace.status, strict=True)
                    if w >= back and s["comm_ok"]
                )
                # a new session (endpoints, channel, session, node types: 8-20 ms here)
                # within two periods of the server being back
                assert reconnected - back <= 2 * cfg.period_s / TANK_SPEED + 0.01
                assert "comm" not in gw.loop.faults.active
                await asyncio.sleep(0.5)  # 20 periods
                # the restarted PLC's node reads its power-up MONITOR: a mode with less
                # authority written during the loss is honoured (docs/plc-interface.md);
                # the gateway watches and writes nothing to the restarted PLC
                assert gw.loop.status.mode.name == "MONITOR"
                assert emu2.runner.read("mode_request") == 0
                emu2.runner.write("y1_sp", 6.0)
                emu2.runner.write("mode_request", 2)  # the operator's new request
                await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO again")
                t0 = plant_time(emu2)
                await until(lambda: plant_time(emu2) > t0 + 80, 10, "80 s of tracking")
                assert abs(emu2.runner.read("y1") - 6.0) < 0.2
                assert "write" not in gw.loop.faults.active  # before the test stops the PLC
            finally:
                await second.__aexit__(None, None, None)
        for s in gw.trace.status:
            assert all(math.isfinite(v) for v in s["u"].values())
        assert "internal" not in gw.loop.faults.active
    finally:
        await first.__aexit__(None, None, None)


# ------------------------------------------------------------------------ security
@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A loop directory laid out as the secure file expects (``pki/...``) + server PKI."""
    root = tmp_path_factory.mktemp("loop")
    (root / "pki").mkdir()
    create_client_certificate(
        root / "pki" / "client-cert.der",
        root / "pki" / "client-key.pem",
        application_uri="urn:apc-gateway:client",  # as in the shipped file
    )
    server = make_self_signed_certificate(
        root / "server", "plant-emulator", application_uri=application_uri_for("quadtank")
    )
    impostor = make_self_signed_certificate(
        root / "impostor", "plant-emulator", application_uri=application_uri_for("quadtank")
    )
    for src, dst in (
        (server.certificate, "server-cert.der"),
        (impostor.certificate, "impostor.der"),
    ):
        cert = x509.load_pem_x509_certificate(src.read_bytes())
        (root / "pki" / dst).write_bytes(cert.public_bytes(serialization.Encoding.DER))
    trusted = root / "server-trusts"
    trusted.mkdir()
    shutil.copy(root / "pki" / "client-cert.der", trusted / "gateway.der")
    return root


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def secure_emu(pki: Path) -> AsyncIterator[PlantEmulator]:
    security = ServerSecurity(
        certificate=pki / "server" / "plant-emulator.pem",
        private_key=pki / "server" / "plant-emulator.key.pem",
        trusted_certificates=pki / "server-trusts",
        users={"operator": PASSWORD},
    )
    async with opcua_emulator(speed=TANK_SPEED, security=security) as emu:
        yield emu


async def _refused_run(
    cfg: LoopConfig, emu: PlantEmulator, loop_dir: Path, state: Path, speed: float = TANK_SPEED
):
    """Run the gateway against a refusing server; return (comm fault message, loop)."""
    async with gateway(
        cfg,
        speed=speed,
        clock_source=lambda: plant_time(emu),
        state_dir=state,
        path=loop_dir / "loop.toml",
    ) as gw:
        await until(lambda: len(gw.trace.t) > 5, 10, "first cycles")
        await until(lambda: "comm" in gw.loop.faults.active, 5, "the comm fault")
        await asyncio.sleep(0.3)  # a dozen periods: it stays refused, nothing crashes
        assert not gw.task.done()
        message = gw.loop.faults.active["comm"][0]
        loop = gw.loop
        assert all(not s["comm_ok"] for s in gw.trace.status)
    assert loop.status.mode.name in ("MONITOR", "HOLD")
    assert "internal" not in loop.faults.active
    return message, loop


async def test_secure_loop_file_connects_with_its_certificate_and_user(
    secure_emu, pki, tmp_path, monkeypatch
):
    monkeypatch.setenv("APC_OPCUA_PASSWORD", PASSWORD)
    emu = secure_emu
    cfg = opcua_config("quadtank-opcua-secure.toml", emu)
    assert cfg.plant.require_security and cfg.plant.security.mode == "SignAndEncrypt"
    async with gateway(
        cfg,
        speed=TANK_SPEED,
        clock_source=lambda: plant_time(emu),
        state_dir=tmp_path,
        path=pki / "quadtank-opcua-secure.toml",  # pki/... resolve against this directory
    ) as gw:
        await until(lambda: len(gw.trace.t) > 5, 10, "first cycles")
        assert all(s["comm_ok"] for s in gw.trace.status)
        emu.runner.write("mode_request", 2)
        await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO")
        assert emu.runner.heartbeat_armed  # it writes over the encrypted channel
        emu.runner.write("mode_request", 0)
        await until(lambda: gw.loop.status.mode.name == "MONITOR", 5, "MONITOR")
    assert not gw.loop.faults.active


async def test_wrong_password_is_a_clear_fault_and_the_loop_does_not_write(
    secure_emu, pki, tmp_path, monkeypatch, caplog
):
    monkeypatch.setenv("APC_OPCUA_PASSWORD", "not-the-password")
    caplog.set_level(logging.ERROR, logger=ADAPTER_LOG)
    cfg = opcua_config("quadtank-opcua-secure.toml", secure_emu)
    heartbeat = secure_emu.runner.read("heartbeat")
    message, _ = await _refused_run(cfg, secure_emu, pki, tmp_path)
    assert "the server refused the user 'operator': BadUserAccessDenied" in message
    assert secure_emu.runner.read("heartbeat") == heartbeat  # nothing was written
    logged = [r.message for r in caplog.records if r.name == ADAPTER_LOG]
    assert len(logged) == 1 and "BadUserAccessDenied" in logged[0]  # once, not per cycle


async def test_untrusted_server_certificate_is_a_clear_fault(
    secure_emu, pki, tmp_path, monkeypatch
):
    monkeypatch.setenv("APC_OPCUA_PASSWORD", PASSWORD)
    cfg = opcua_config("quadtank-opcua-secure.toml", secure_emu)
    security = cfg.plant.security.model_copy(update={"server_certificate": "pki/impostor.der"})
    cfg = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"security": security})})
    message, _ = await _refused_run(cfg, secure_emu, pki, tmp_path)
    assert "server certificate not trusted: it is not the pinned certificate" in message
    assert "impostor.der" in message


async def test_no_security_endpoint_is_refused_when_security_is_required(
    drone_emu, pki, tmp_path, monkeypatch
):
    monkeypatch.setenv("APC_OPCUA_PASSWORD", PASSWORD)
    secure_plant = load_loop_config(CONFIGS / "quadtank-opcua-secure.toml").plant
    cfg = opcua_config(
        "drone-opcua.toml",
        drone_emu,
        security=secure_plant.security,
        require_security=True,
        timeout_s=0.25,
    )
    message, _ = await _refused_run(cfg, drone_emu, pki, tmp_path, speed=DRONE_SPEED)
    assert (
        "security is required (require_security = true) but the server offers only "
        "NoSecurity: refusing to connect without security"
    ) in message
