"""``apc-gateway steptest`` refuses hostile arguments before it connects to the plant.

The loop file points at a port nothing listens on: every case must be refused (one line,
exit 2) before a connection is tried, so nothing can be written to a plant.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from apc_gateway.cli import main

ROOT = Path(__file__).resolve().parents[2]
LOOP = ROOT / "configs" / "quadtank-modbus.toml"


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            ["--tau", "1e300"],
            "tau: 1e+300 s is over 1000000 periods of 1 s: no step test can be that long (is "
            "the unit seconds?)",
        ),
        (
            ["--tau", "10", "--duration", "1e300"],
            "duration: 1e+300 s is 1e+300 periods of 1 s: a test holds at most 1000000",
        ),
        (
            ["--tau", "1e7", "--signal", "steps"],
            "tau: 1e+07 s is over 1000000 periods of 1 s: no step test can be that long (is "
            "the unit seconds?)",
        ),
        (["--tau", "10", "--seed", "-1"], "argument --seed: must be in 0..4294967295, got -1"),
        (
            ["--tau", "10", "--seed", str(10**23)],
            f"argument --seed: must be in 0..4294967295, got {10**23}",
        ),
    ],
)
def test_refused_before_connecting(tmp_path, capsys, extra, message):
    out = tmp_path / "s.csv"
    argv = ["steptest", str(LOOP), "--amplitude", "1", "--out", str(out), "--no-telemetry"]
    assert main([*argv, *extra]) == 2
    stdout, err = capsys.readouterr()
    assert (stdout, err) == ("", f"apc-gateway steptest: {message}\n")
    assert not out.exists()


def test_out_that_is_a_directory(tmp_path, capsys):
    argv = ["steptest", str(LOOP), "--amplitude", "1", "--tau", "10", "--out", str(tmp_path)]
    assert main([*argv, "--no-telemetry"]) == 2
    stdout, err = capsys.readouterr()
    assert (stdout, err) == (
        "",
        f"apc-gateway steptest: --out {tmp_path}: is a directory, not a file\n",
    )
