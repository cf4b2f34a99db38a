"""The README's main job from a wheel install: ``apc-gateway demo`` outside the checkout.

The wheel is built from a copy of the sources (``pip wheel --no-deps
--no-build-isolation``, the dev venv's setuptools: no network), installed without its
dependencies into a fresh venv outside the checkout, and that venv finds numpy, pymodbus
and the rest through a ``.pth`` line naming the dev venv's site-packages, *after* its own:
the package itself comes from the wheel, never from the source tree. The demo then runs
from an empty working directory at 50x.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _run(argv: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PIP_NO_INDEX"] = "1"  # offline: nothing may come from a package index
    return subprocess.run(
        argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory) -> Path:
    """A venv outside the checkout with the project's wheel and no source tree."""
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("apc_gateway", "plant_emulators"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    dist = base / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    built = _run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "--wheel-dir", str(dist), str(src)],
        cwd=base,
        timeout=180,
    )
    assert built.returncode == 0, built.stdout + built.stderr
    (wheel,) = dist.glob("apc_gateway-*.whl")

    venv = base / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=base, timeout=60)
    assert made.returncode == 0, made.stderr
    python = venv / "bin" / "python"
    installed = _run(
        [*pip, "--python", str(python), "install", "--no-deps", str(wheel)], cwd=base, timeout=180
    )
    assert installed.returncode == 0, installed.stdout + installed.stderr
    site = Path(
        _run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            cwd=base,
            timeout=60,
        ).stdout.strip()
    )
    # the dependencies from the dev venv, searched after the wheel's own files
    (site / "zz-dev-venv-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv


def test_the_wheel_carries_the_demo_loop_file(wheel_venv):
    probe = _run(
        [
            str(wheel_venv / "bin" / "python"),
            "-c",
            "import apc_gateway, plant_emulators\n"
            "from apc_gateway.demo import shipped_config\n"
            "print(apc_gateway.__file__); print(plant_emulators.__file__); print(shipped_config())",
        ],
        cwd=wheel_venv,
        timeout=60,
    )
    assert probe.returncode == 0, probe.stderr
    package, emulators, loop_file = (Path(line) for line in probe.stdout.split())
    for path in (package, emulators, loop_file):
        assert path.is_relative_to(wheel_venv), f"{path} is not from the wheel's venv"
    assert loop_file.read_bytes() == (ROOT / "configs" / "quadtank-modbus.toml").read_bytes()


def test_demo_runs_from_the_wheel_outside_the_checkout(wheel_venv, tmp_path):
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    proc = _run(
        [str(wheel_venv / "bin" / "apc-gateway"), "demo", "--speed", "50"], cwd=cwd, timeout=150
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "gateway on quadtank-modbus.toml; 580 s of plant time" in out
    assert "t=10 s: write {'mode_request': 2}" in out
    rows = {
        m["level"]: m
        for m in re.finditer(
            r"^(?P<level>y[12])\s+(?P<ise>\S+)\s+(?P<iae>\S+)\s+(?P<itae>\S+)"
            r"\s+(?P<overshoot>\S+)\s+(?P<final>\S+)$",
            out,
            re.MULTILINE,
        )
    }
    assert sorted(rows) == ["y1", "y2"], out[-2000:]
    for row in rows.values():
        ise, iae, final = float(row["ise"]), float(row["iae"]), float(row["final"])
        assert math.isfinite(ise) and 0 < ise < 50, row.group(0)
        assert 0 < iae < 60, row.group(0)
        assert 0 <= float(row["overshoot"]) < 25, row.group(0)
        assert final < 0.05, row.group(0)  # on its last setpoint, within 50 mV
    # the figure: a PNG in the working directory, not in the checkout
    png = cwd / "out" / "demo-quadtank.png"
    assert "plot written to out/demo-quadtank.png" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 20_000
    # the loop was handed back on stop, as from a checkout
    assert "quadtank: stop: wrote mode = 1" in proc.stderr
