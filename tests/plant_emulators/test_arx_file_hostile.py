"""Hostile ARX model files: ``plant-emulator arx --model`` and ``simulate --plant arx:``.

Each file spoils the example model once; both commands must say what is wrong in one line
and exit 2 (no traceback, no plant served, no simulation run).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from apc_gateway.cli import main as gateway_main
from plant_emulators.cli import main as emulator_main

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "configs" / "models" / "mixer-2x3.toml"
LOOP = ROOT / "configs" / "mixer-modbus.toml"
TEXT = MODEL.read_text(encoding="utf-8")

CASES = [
    (
        "unstable",
        TEXT.replace("[[1.3, 0.1], [0.05, 1.1]]", "[[1.9, 0.1], [0.05, 1.8]]"),
        "A: the model is unstable (largest pole |z| = 1.69935, must be < 1): its outputs would "
        "grow without bound",
    ),
    (
        "noise-bool",
        TEXT.replace("noise_std = 0.01", "noise_std = true"),
        "noise_std: must be a number >= 0",
    ),
    (
        "noise-huge",
        TEXT.replace("noise_std = 0.01", "noise_std = 1e300"),
        "noise_std: 1e+300 is not below the width of output q1's range [0, 100]",
    ),
    (
        "unit-list",
        TEXT.replace('unit = "%"', 'unit = ["%"]', 1),
        "outputs[0].unit: must be a string of one line, got ['%']",
    ),
    (
        "tiny-period",
        TEXT.replace("sample_time_s = 1.0", "sample_time_s = 1e-300"),
        "sample_time_s: 1e-300 s is below 0.001 s (1 ms): the emulator could not keep up with it",
    ),
    ("nan", TEXT.replace("-0.42", "nan"), "A: every coefficient must be finite"),
]


@pytest.mark.parametrize(("name", "text", "message"), CASES, ids=[c[0] for c in CASES])
def test_plant_emulator_refuses_the_file(tmp_path, capsys, name, text, message):
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    assert emulator_main(["arx", "--model", str(path), "--print-map"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"plant-emulator: error: argument --model: {path}: {message}\n"


@pytest.mark.parametrize(("name", "text", "message"), CASES, ids=[c[0] for c in CASES])
def test_simulate_refuses_the_file(tmp_path, capsys, name, text, message):
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    argv = ["simulate", str(LOOP), "--scenario", "mixer-steps", "--plant", f"arx:{path}"]
    assert gateway_main(argv) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"apc-gateway simulate: --plant arx:{path}: {path}: {message}\n"


def test_a_bom_is_read(tmp_path, capsys):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + TEXT.encode())
    assert emulator_main(["arx", "--model", str(path), "--print-map"]) == 0
    assert "mode_request" in capsys.readouterr().out


@pytest.mark.parametrize("plant", ["arx:model.toml", "identified"])
def test_simulate_without_a_loop_file_refuses_a_file_plant(capsys, plant):
    assert gateway_main(["simulate", "--plant", plant]) == 2
    assert capsys.readouterr().err == (
        f"apc-gateway simulate: --plant {plant} needs a loop file (and --scenario): without "
        "one the plant is drone, arx or all\n"
    )


def test_simulate_scenario_files_that_are_not_text(tmp_path, capsys):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe")
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    for path, message in (
        (binary, "not UTF-8 text (invalid start byte at byte 0)"),
        (folder, "is a directory, not a scenario file"),
    ):
        argv = ["simulate", str(LOOP), "--scenario", str(path), "--plant", f"arx:{MODEL}"]
        assert gateway_main(argv) == 2
        assert capsys.readouterr() == ("", f"{path}: {message}\n")
