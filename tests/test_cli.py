"""The apc-gateway command line: exit codes, messages, and the offline simulation."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from apc_gateway.cli import main


def test_simulate_reports_indices_and_meets_the_drone_bounds(capsys):
    assert main(["simulate", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    drone = {row["name"]: row for row in report["drone"]["outputs"]}
    assert set(drone) == {"x", "y", "z", "yaw"}
    for row in drone.values():
        assert row["overshoot_pct"] <= 2.0
        assert row["final_error"] < 1e-3
        assert 0 < row["ise"] < row["iae"] * 10
    arx = report["arx"]["outputs"]
    assert [row["name"] for row in arx] == ["y1", "y2"]
    assert all(row["final_error"] < 0.05 for row in arx)  # noisy plant (std 0.01)


def test_simulate_prints_a_table(capsys):
    assert main(["simulate", "--plant", "drone"]) == 0
    out = capsys.readouterr().out
    assert "ISE" in out and "ITAE" in out and "yaw" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["simulate", "--plant", "boat"],
            "argument --plant: 'boat': expected quadtank, drone, arx, all, identified or arx:",
        ),
        (["bench", "controller", "--samples", "0"], "argument --samples: must be >= 1, got 0"),
        (["bench", "controller", "--samples", "x"], "must be a whole number, got 'x'"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err
    assert err.count("\n") == 1


def test_bench_controller_json_shape(capsys):
    """The benchmark's output format (its figures are not judged here)."""
    assert main(["bench", "controller", "--samples", "60", "--json"]) == 0
    cases = json.loads(capsys.readouterr().out)["cases"]
    names = [c["name"] for c in cases]
    assert names[0].startswith("drone") and "tank" in names[2] and "large" in names[3]
    for case in cases:
        assert {"name", "apc_step_us_median", "mpc_step_us_median", "ratio"} <= set(case)
        assert case["apc_step_us_median"] > 0
    assert cases[0]["mpc_step_us_median"] > 0 and cases[0]["ratio"] > 0
    assert cases[2]["mpc_step_us_median"] is None and cases[2]["ratio"] is None


def test_console_script_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "apc_gateway.cli", "simulate", "--plant", "drone", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "drone" in json.loads(proc.stdout)


def test_run_refuses_a_secret_file_readable_by_others(tmp_path, capsys, monkeypatch):
    import shutil

    from apc_gateway.certs import create_client_certificate

    root = Path(__file__).resolve().parents[1]
    cfg = tmp_path / "tank.toml"
    shutil.copy(root / "configs" / "quadtank-opcua-secure.toml", cfg)
    pki = tmp_path / "pki"
    pki.mkdir()
    create_client_certificate(
        pki / "client-cert.der", pki / "client-key.pem", application_uri="urn:apc-gateway:client"
    )
    create_client_certificate(
        pki / "server-cert.der", pki / "server-key.pem", application_uri="urn:server"
    )
    (pki / "client-key.pem").chmod(0o644)
    monkeypatch.setenv("APC_OPCUA_PASSWORD", "secret")
    assert main(["run", str(cfg)]) == 2
    err = capsys.readouterr().err
    key = pki / "client-key.pem"
    assert f"{key}: readable by group or others (mode 0644); run: chmod 600 {key}" in err
    assert "Traceback" not in err


def test_version_on_both_command_lines(capsys):
    from importlib.metadata import version

    from apc_gateway.cli import main as gateway_main
    from plant_emulators.cli import main as emulator_main

    assert gateway_main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"apc-gateway {version('apc-gateway')}"
    assert emulator_main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"plant-emulator {version('apc-gateway')}"


def test_health_file_has_one_name_on_both_commands(tmp_path, capsys):
    from apc_gateway.cli import main

    f = tmp_path / "h"
    assert main(["health", "--health-file", str(f)]) == 1  # missing file: unhealthy, no usage error
    assert main(["health", "--file", str(f)]) == 1
    capsys.readouterr()
