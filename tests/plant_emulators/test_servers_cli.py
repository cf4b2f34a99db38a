"""The ``plant-emulator`` command: in process for arguments, as a subprocess for serving."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import pytest_asyncio
from asyncua import Client
from pymodbus.client import AsyncModbusTcpClient

from plant_emulators.cli import main
from plant_emulators.servers.signal_map import drone_signal_map, quadtank_signal_map

F32 = AsyncModbusTcpClient.DATATYPE.FLOAT32


# ------------------------------------------------------------- in process
@pytest.mark.parametrize(
    ("plant", "sm"), [("quadtank", quadtank_signal_map()), ("drone", drone_signal_map())]
)
def test_print_map_json_contains_every_signal(plant, sm, capsys) -> None:
    assert main([plant, "--print-map", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["plant"] == plant
    by_name = {s["name"]: s for s in out["signals"]}
    assert list(by_name) == list(sm.names)
    for sig in sm:
        entry = by_name[sig.name]
        assert entry["modbus_table"] == sig.table and entry["modbus_address"] == sig.address
        assert entry["modbus_type"] == sig.dtype and entry["opcua_node_id"] == sig.node_id()
    assert out["modbus"]["float32_word_order"] == "big"


def test_print_map_table(capsys) -> None:
    assert main(["quadtank", "--print-map", "--params", "johansson-plus"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^v1\s+command\s+holding_register\s+102\s+float32", out, re.M)
    assert "MONITOR=0, MANUAL=1, AUTO=2, HOLD=3" in out


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (["tank", "--modbus", "127.0.0.1:0"], "argument plant"),
        (["quadtank", "--modbus", "127.0.0.1:70000"], "argument --modbus"),
        (["quadtank", "--modbus", "localhost"], "argument --modbus"),
        (["quadtank", "--opcua", "http://127.0.0.1:4840"], "argument --opcua"),
        (["quadtank", "--modbus", ":0", "--speed", "0"], "argument --modbus"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--speed", "-3"], "argument --speed"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--params", "nope.toml"], "argument --params"),
        (["drone", "--modbus", "127.0.0.1:0", "--params", "paper"], "argument --params"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--fault", "nan:v9"], "argument --fault"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--fault", "boom"], "argument --fault"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--safe-output", "1,2,3"], "--safe-output"),
        (["drone", "--modbus", "127.0.0.1:0", "--safe-output", "u_x=5"], "--safe-output"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--device-id", "0"], "argument --device-id"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--heartbeat-timeout", "x"], "--heartbeat"),
        (["quadtank", "--modbus", "127.0.0.1:0", "--bogus"], "unrecognized arguments"),
        (["quadtank"], "--modbus --opcua"),
        (["quadtank", "--opcua", "opc.tcp://127.0.0.1:0/x", "--opcua-cert", "c"], "--opcua-cert"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv, names, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("plant-emulator: error: "), err
    assert names in err and "Traceback" not in err


def test_bad_argument_from_the_real_entry_point() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "plant_emulators", "quadtank", "--modbus", "127.0.0.1:x"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        "plant-emulator: error: argument --modbus: port must be an integer, got 'x'"
    ]


# -------------------------------------------------------------- as a server
@dataclass
class Running:
    proc: asyncio.subprocess.Process
    ready: dict[str, str]
    stderr: Path


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def running(tmp_path_factory) -> AsyncIterator[Running]:
    stderr = tmp_path_factory.mktemp("cli") / "stderr.log"
    with stderr.open("wb") as err:
        proc = await asyncio.create_subprocess_exec(
            *(sys.executable, "-m", "plant_emulators", "quadtank"),
            *("--modbus", "127.0.0.1:0", "--opcua", "opc.tcp://127.0.0.1:0/apc/quadtank"),
            *("--control", "127.0.0.1:0", "--speed", "20", "--heartbeat-timeout", "0"),
            stdout=asyncio.subprocess.PIPE,
            stderr=err,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        line = await asyncio.wait_for(proc.stdout.readline(), 30)
        text = line.decode().strip()
        assert text.startswith("ready plant=quadtank "), (text, stderr.read_text())
        ready = dict(part.split("=", 1) for part in text.split()[1:])
        yield Running(proc, ready, stderr)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


module_loop = pytest.mark.asyncio(loop_scope="module")


@module_loop
async def test_ready_line_names_every_endpoint(running) -> None:
    assert set(running.ready) == {"plant", "modbus", "opcua", "control"}
    assert re.fullmatch(r"127\.0\.0\.1:\d+", running.ready["modbus"])
    assert re.fullmatch(r"opc\.tcp://127\.0\.0\.1:\d+/apc/quadtank", running.ready["opcua"])
    assert not running.ready["modbus"].endswith(":0")


@module_loop
async def test_both_protocols_serve_the_same_plant(running) -> None:
    host, port = running.ready["modbus"].split(":")
    mb = AsyncModbusTcpClient(host, port=int(port), timeout=1)
    await mb.connect()
    try:
        regs = mb.convert_to_registers(4.0, F32, word_order="big")
        assert not (await mb.write_registers(102, regs, device_id=1)).isError()
        async with Client(running.ready["opcua"], timeout=2) as ua_client:
            ns = await ua_client.get_namespace_index("urn:apc-gateway:plant-emulator:quadtank")
            assert await ua_client.get_node(f"ns={ns};s=quadtank.v1").read_value() == 4.0
            y1 = await ua_client.get_node(f"ns={ns};s=quadtank.y1").read_value()
            assert 0.0 < y1 < 10.0
    finally:
        mb.close()


@module_loop
async def test_keeps_time_at_speed_20(running) -> None:
    host, port = running.ready["modbus"].split(":")
    mb = AsyncModbusTcpClient(host, port=int(port), timeout=1)
    await mb.connect()

    async def sample() -> tuple[float, float]:
        t0 = time.monotonic()
        rr = await mb.read_input_registers(2, count=2, device_id=1)
        t1 = time.monotonic()
        return (t0 + t1) / 2, mb.convert_from_registers(rr.registers, F32, word_order="big")

    try:
        w0, p0 = await sample()
        await asyncio.sleep(10.0)
        w1, p1 = await sample()
    finally:
        mb.close()
    ratio = (p1 - p0) / (20.0 * (w1 - w0))
    print(f"plant time / (20 x wall time) over {w1 - w0:.3f} s: {ratio:.5f}")
    assert abs(ratio - 1.0) < 0.02


@module_loop
async def test_sigterm_exits_0(running) -> None:
    reader, writer = await asyncio.open_connection(*running.ready["control"].split(":"))
    writer.write(b'{"status": true}\n')
    status = json.loads(await asyncio.wait_for(reader.readline(), 2))["status"]
    writer.close()
    assert status["overruns"] <= status["steps"] // 20  # the loop kept up
    running.proc.send_signal(signal.SIGTERM)
    assert await asyncio.wait_for(running.proc.wait(), 10) == 0
    log = running.stderr.read_text()
    assert "Traceback" not in log and "stopping" in log
