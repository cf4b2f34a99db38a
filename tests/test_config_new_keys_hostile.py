"""``apc-gateway check`` on loop files with hostile values of the newer keys.

``operating_limits``, ``plant.time_modbus`` and ``plant.write_read``: one line per problem
naming the key, exit 2.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from apc_gateway.cli import main

ROOT = Path(__file__).resolve().parents[1]
TANK = (ROOT / "configs" / "quadtank-modbus.toml").read_text(encoding="utf-8")
TIME = 'time_modbus = { table = "input", address = 2, type = "float32" }'
RANGE = "range = [0.0, 10.0]\nmax_rate"


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            TIME,
            'time_modbus = { table = "input", address = 4, type = "float32" }',
            "plant.time_modbus: overlaps outputs[0].modbus (input address 4)",
        ),
        (
            TIME,
            'time_modbus = { table = "holding", address = 102, type = "float32" }',
            "plant.time_modbus: overlaps inputs[0].modbus (holding address 102)",
        ),
        (
            TIME,
            'time_modbus = { table = "input", address = 65535, type = "float32" }',
            "plant.time_modbus: a float32 at address 65535 runs past 65535",
        ),
        (TIME, "time_modbus = 5", "plant.time_modbus: must be a table, got 5"),
        (
            'word_order = "big"',
            'word_order = "big"\nwrite_read = "fc16"',
            "plant.write_read: must be one of 'off' or 'fc23', got \"fc16\"",
        ),
        (
            RANGE,
            "range = [0.0, 10.0]\noperating_limits = [nan, 5.0]\nmax_rate",
            "outputs[0].operating_limits[0]: must be a finite number, got NaN",
        ),
        (
            RANGE,
            "range = [0.0, 10.0]\noperating_limits = [9.0, 1.0]\nmax_rate",
            "outputs[0].operating_limits: must be [low, high] with low < high, got [9.0, 1.0]",
        ),
        (
            RANGE,
            "range = [0.0, 10.0]\noperating_limits = [-1.0, 11.0]\nmax_rate",
            "outputs[0]: operating_limits [-1.0, 11.0] must lie inside the range [0.0, 10.0]",
        ),
    ],
)
def test_check_names_the_key(tmp_path, capsys, old, new, message):
    assert old in TANK
    path = tmp_path / "loop.toml"
    path.write_text(TANK.replace(old, new, 1), encoding="utf-8")
    assert main(["check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err == f"{path}: {message}\n"
