"""`apc-gateway health --file F --max-age S`: the container HEALTHCHECK."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from apc_gateway.cli import main


def test_fresh_file_exits_0(tmp_path, capsys):
    f = tmp_path / "healthy"
    f.write_text("")
    assert main(["health", "--file", str(f), "--max-age", "10"]) == 0
    out = capsys.readouterr()
    assert out.out.startswith("healthy:") and out.err == ""


def test_stale_file_exits_1_with_one_line(tmp_path, capsys):
    f = tmp_path / "healthy"
    f.write_text("")
    old = time.time() - 60
    os.utime(f, (old, old))
    assert main(["health", "--file", str(f), "--max-age", "15"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"unhealthy: {f} last updated 6")  # 60.x s ago
    assert "max 15 s" in err and "stalled or cannot reach its PLC" in err


def test_missing_file_exits_1(tmp_path, capsys):
    f = tmp_path / "nothing"
    assert main(["health", "--file", str(f)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist" in err


def test_default_max_age_is_10_s(tmp_path):
    f = tmp_path / "healthy"
    f.write_text("")
    old = time.time() - 11
    os.utime(f, (old, old))
    assert main(["health", "--file", str(f)]) == 1
    old = time.time() - 9
    os.utime(f, (old, old))
    assert main(["health", "--file", str(f)]) == 0


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert main(["health", "--file", str(tmp_path / "x"), "--max-age", "0"]) == 2
    assert "argument --max-age: must be a finite number > 0, got 0" in capsys.readouterr().err
    assert main(["health"]) == 2
    assert "--file" in capsys.readouterr().err


def test_as_a_process_it_is_quick_and_imports_nothing_heavy(tmp_path):
    """A HEALTHCHECK runs every few seconds: no numpy, zenoh or pymodbus import."""
    f = tmp_path / "healthy"
    f.write_text("")
    code = (
        "import sys; from apc_gateway.cli import main; rc = main(sys.argv[1:]); "
        "heavy = [m for m in ('numpy', 'zenoh', 'pymodbus', 'asyncio') if m in sys.modules]; "
        "print(heavy); sys.exit(rc)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "health", "--file", str(f)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("[]"), proc.stdout


def test_run_refuses_a_health_file_in_a_missing_directory(tmp_path, capsys):
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[2] / "configs" / "quadtank-modbus.toml"
    bad = tmp_path / "no" / "such" / "dir" / "healthy"
    assert main(["run", str(cfg), "--health-file", str(bad)]) == 2
    assert "--health-file" in capsys.readouterr().err
