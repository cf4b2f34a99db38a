"""``apc-gateway steptest`` as the command line runs it, against a real emulator (Modbus TCP
on 127.0.0.1, a free port), TEST granted through the PLC's mode register."""

from __future__ import annotations

import asyncio

import numpy as np
from conftest import CONFIGS, emulator, until

from apc_gateway.cli import main
from apc_gateway.datafile import read_datafile

SPEED = 5.0  # a 200 ms wall period: room for a loaded machine


async def test_steptest_command_runs_a_test_granted_by_the_mode_register(tmp_path, capsys):
    async with emulator(speed=SPEED, heartbeat_timeout=10.0) as emu:
        _, port = emu.modbus_address
        loop = tmp_path / "tank.toml"
        loop.write_text(
            (CONFIGS / "quadtank-modbus.toml")
            .read_text()
            .replace("port = 5020", f"port = {port}")
            .replace("timeout_s = 0.25", "timeout_s = 2.0")  # a slow reply: late, not bad
            .replace('path = "state/quadtank.json"', f'path = "{tmp_path / "state.json"}"')
        )
        out = tmp_path / "test.csv"
        argv = [
            "steptest", str(loop), "--amplitude", "0.3", "--tau", "6", "--duration", "40",
            "--out", str(out), "--speed", str(SPEED), "--no-telemetry",
        ]  # fmt: skip
        task = asyncio.create_task(asyncio.to_thread(main, argv))
        # the test's loop runs (it feeds the PLC's heartbeat): then the operator grants
        await until(lambda: emu.runner.heartbeat_armed, 30, "the step test's first cycles")
        await asyncio.sleep(1.0)
        emu.runner.write("mode_request", 4)  # the operator grants TEST at the PLC
        code = await asyncio.wait_for(task, 120)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "test finished: step test finished" in captured.out
    assert f"next: apc-gateway identify {out} --loop {loop}" in captured.out
    assert "grant TEST (code 4) to start" in captured.err
    df = read_datafile(out)
    modes = df.column("mode")
    assert modes.count("TEST") >= 40 and modes[-1] == "MANUAL"
    u = np.array(df.column("u.v1"))
    assert set(np.round(u[np.array(modes) == "TEST"], 6)) <= {2.2, 2.5, 2.8}
    assert df.meta["speed"] == "5" and df.meta["loop_file"] == str(loop)
