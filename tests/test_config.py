"""Loop files: the shipped ones pass, broken ones are refused with file, key path, reason."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from apc_gateway.cli import main
from apc_gateway.config import ConfigError, config_json_schema, load_loop_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SHIPPED = sorted(CONFIGS.glob("*.toml"))


def test_there_are_shipped_configs():
    assert {p.name for p in SHIPPED} >= {"quadtank-modbus.toml", "drone-modbus.toml"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_check_passes_on_every_shipped_config(path, capsys):
    assert main(["check", str(path)]) == 0
    assert capsys.readouterr().out.startswith(f"{path}: ok (loop ")


def _broken(tmp_path: Path, old: str, new: str, name: str = "tank.toml") -> Path:
    text = (CONFIGS / "quadtank-modbus.toml").read_text()
    assert old in text, old
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("horizon = 4", "horizon = 0", "controller.horizon: must be >= 1, got 0"),
        (
            'offset = "delta"',
            'offset = "integral"',
            "controller.offset: must be one of 'none', 'bias' or 'delta', got \"integral\"",
        ),
        ("period_s = 1.0", "period_s = -1.0", "period_s: must be >= 0.001, got -1.0"),
        ("port = 5020", 'port = "x"', 'plant.port: must be a whole number, got "x"'),
        ("port = 5020", "port = 70000", "plant.port: must be <= 65535, got 70000"),
        ('name = "quadtank"', 'name = "tank 1"', "name: must start with a letter"),
        ("safe = 0.0", "safe = 12.0", "inputs[0]: safe = 12.0 is outside the range [0.0, 10.0]"),
        (
            "range = [0.0, 10.0]",
            "range = [10.0, 0.0]",
            "outputs[0].range: must be [low, high] with low < high, got [10.0, 0.0]",
        ),
        ("forgetting = 1.0", "forgeting = 1.0", "controller.adaptation.forgeting: unknown key"),
        (
            "reset_holdoff = 20",
            "reset_holdoff = 20\nreset_skip = -1",
            "controller.adaptation.reset_skip: must be >= 0, got -1",
        ),
        (
            "address = 106,",
            "address = 4,",
            "outputs[0].setpoint_modbus: table 'input' cannot be written",
        ),
        (
            'modbus = { table = "holding", address = 104, type = "float32" }',
            'modbus = { table = "holding", address = 103, type = "float32" }',
            "inputs[1].modbus: overlaps inputs[0].modbus (holding address 103)",
        ),
        (
            "A = [[[1.80292, 0.0321], [0.01289, 1.79744]], ",
            "A = [[[1.80292, 0.0321, 1.0], [0.01289, 1.79744, 1.0]], ",
            "controller.prior.A[0][0]: has 3 entries, need 2, one per output "
            "(n x outputs x outputs = 2 x 2 x 2)",
        ),
    ],
)
def test_broken_configs_name_the_key_path(tmp_path, capsys, old, new, expected):
    if old == "address = 106,":
        old, new = (
            'setpoint_modbus = { table = "holding", address = 106,',
            'setpoint_modbus = { table = "input", address = 30,',
        )
    path = _broken(tmp_path, old, new)
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: {expected}" in err
    assert "Traceback" not in err


def test_unreadable_files_are_clear_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nperiod_s = [')
    assert main(["check", str(bad), str(tmp_path / "missing.toml")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith(f"{bad}: not valid TOML: ")
    assert err[1] == f"{tmp_path / 'missing.toml'}: no such file"


def test_odd_paths_are_clear_errors_and_never_block(tmp_path, capsys):
    fifo = tmp_path / "loop.toml"
    os.mkfifo(fifo)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (4 << 20))
    assert main(["check", str(fifo), str(tmp_path), str(big)]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"{fifo}: not a regular file",
        f"{tmp_path}: is a directory, not a loop file",
        f"{big}: larger than 4 MiB: not a loop file",
    ]


def test_errors_are_collected_not_stopped_at_the_first(tmp_path):
    text = (CONFIGS / "quadtank-modbus.toml").read_text()
    text = text.replace("horizon = 4", "horizon = 0").replace("n = 2", "n = -1")
    path = tmp_path / "two.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_loop_config(path)
    assert len(info.value.errors) == 2


def test_run_refuses_a_bad_file_with_exit_2(tmp_path, capsys):
    path = _broken(tmp_path, "horizon = 4", "horizon = 0")
    assert main(["run", str(path)]) == 2
    assert "controller.horizon: must be >= 1, got 0" in capsys.readouterr().err


def test_schema_is_json_schema_of_the_format(capsys):
    assert main(["schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert {"name", "period_s", "plant", "outputs", "inputs", "controller"} <= set(
        schema["required"]
    )
    assert schema == config_json_schema()
