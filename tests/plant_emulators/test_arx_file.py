"""ARX model files and ``plant-emulator arx``: parsing, the plant at rest, both protocols."""

from __future__ import annotations

import asyncio
import os
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from asyncua import Client
from pymodbus.client import AsyncModbusTcpClient

from plant_emulators.cli import main
from plant_emulators.models.arx_file import load_arx_model, parse_arx_model
from plant_emulators.models.base import ModelError

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "configs" / "models" / "mixer-2x3.toml"
F32 = AsyncModbusTcpClient.DATATYPE.FLOAT32


def test_the_example_rests_at_its_operating_point_and_has_its_gains():
    spec = load_arx_model(MODEL)
    plant = spec.plant(noise_std=0.0)
    np.testing.assert_allclose(plant.outputs(), spec.y0)
    for _ in range(5):
        np.testing.assert_allclose(plant.step(spec.u0, 1.0), spec.y0, atol=1e-12)
    gain = np.linalg.solve(np.eye(2) - spec.A.sum(axis=0), spec.B.sum(axis=0))
    u = spec.u0 + np.array([1.0, 0.0, 0.0])
    for _ in range(400):
        y = plant.step(u, 1.0)
    np.testing.assert_allclose(y - spec.y0, gain[:, 0], rtol=1e-6)
    # the signals can be put in a loop file's order, by name
    p2 = spec.plant(noise_std=0.0, outputs=["q2", "q1"], inputs=["f3", "f1", "f2"])
    np.testing.assert_allclose(p2.outputs(), spec.y0[::-1])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop("A"), "A: missing"),
        (lambda d: d.update(A=[[[1.0, 0.0]]]), "A: shape (1, 1, 2), need (order, 2, 2)"),
        (
            lambda d: d.update(B=[[[0.1, 0.2], [0.3, 0.4]]]),
            "B: shape (1, 2, 2), need (order, 2, 3)",
        ),
        (lambda d: d.update(colour="red"), "unknown key 'colour'"),
        (lambda d: d["outputs"][0].update(y0=200.0), "outputs[0].y0: 200 is outside its range"),
        (lambda d: d.update(sample_time_s=0), "sample_time_s: must be a number of seconds > 0"),
        (lambda d: d.update(noise_std=-1.0), "noise_std: must be a number >= 0"),
        (lambda d: d.update(A=[[[1.0, 0.0], [0.0, 1.0]]]), "no steady state"),
        (lambda d: d["inputs"][1].update(name="f1"), "names repeat"),
    ],
)
def test_bad_model_files_say_which_key(change, message):
    doc = tomllib.loads(MODEL.read_text())
    change(doc)
    with pytest.raises(ModelError, match=r"model\.toml: ") as exc:
        parse_arx_model(doc, "model.toml")
    assert message in str(exc.value)


def test_the_cli_needs_a_model_for_arx_and_reports_a_bad_one(tmp_path, capsys):
    assert main(["arx", "--print-map"]) == 2
    assert "the arx plant needs one" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n")
    assert main(["arx", "--model", str(bad), "--print-map"]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "Traceback" not in err


async def test_plant_emulator_arx_serves_the_model_over_modbus_and_opcua(tmp_path):
    stderr = tmp_path / "stderr.log"
    with stderr.open("wb") as err:
        proc = await asyncio.create_subprocess_exec(
            *(sys.executable, "-m", "plant_emulators", "arx", "--model", str(MODEL)),
            *("--modbus", "127.0.0.1:0", "--opcua", "opc.tcp://127.0.0.1:0/mixer"),
            *("--speed", "20", "--heartbeat-timeout", "0", "--noise", "0"),
            stdout=asyncio.subprocess.PIPE,
            stderr=err,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        line = (await asyncio.wait_for(proc.stdout.readline(), 30)).decode().strip()
        assert line.startswith("ready plant=arx "), (line, stderr.read_text())
        ready = dict(part.split("=", 1) for part in line.split()[1:])
        host, port = ready["modbus"].split(":")
        mb = AsyncModbusTcpClient(host, port=int(port), timeout=1)
        await mb.connect()
        try:
            rr = await mb.read_input_registers(4, count=4, device_id=1)
            q = [mb.convert_from_registers(rr.registers[i : i + 2], F32) for i in (0, 2)]
            assert q == pytest.approx([40.0, 25.0], abs=1e-4)  # at rest at y0
            regs = mb.convert_to_registers(9.0, F32, word_order="big")  # f1 8 -> 9 t/h
            assert not (await mb.write_registers(102, regs, device_id=1)).isError()
            async with Client(ready["opcua"], timeout=2) as ua:
                ns = await ua.get_namespace_index("urn:apc-gateway:plant-emulator:arx")
                assert await ua.get_node(f"ns={ns};s=arx.f1").read_value() == 9.0
                q1 = ua.get_node(f"ns={ns};s=arx.q1")
                for _ in range(100):  # the plant moves (plant time, at speed 20)
                    if await q1.read_value() > 40.5:
                        break
                    await asyncio.sleep(0.05)
                assert await q1.read_value() > 40.5
        finally:
            mb.close()
    finally:
        if proc.returncode is None:
            proc.terminate()
            try:
                await asyncio.wait_for(proc.wait(), 10)
            except TimeoutError:
                proc.kill()
                await proc.wait()
