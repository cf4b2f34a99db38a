"""The systemd units: `systemd-analyze verify` clean, exposure <= 2.0, the key settings.

``apc-gateway@.service`` (one loop per instance) and ``apc-plant-emulator@.service`` (an
emulated plant for a lab host).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "deploy" / "systemd"
UNIT = UNITS / "apc-gateway@.service"
EMULATOR_UNIT = UNITS / "apc-plant-emulator@.service"
EXEC = "/opt/apc-gateway/bin/apc-gateway"
EXECS = (EXEC, "/opt/apc-gateway/bin/plant-emulator")
MAX_EXPOSURE = 2.0

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed (apt-get install systemd)"
)


def _settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def _system_unit_dir() -> Path | None:
    for d in ("/usr/lib/systemd/system", "/lib/systemd/system"):
        if (Path(d) / "sysinit.target").exists():
            return Path(d)
    return None


def _scratch_root(tmp_path: Path, units: dict[str, str]) -> Path:
    """A root with systemd's own units, the executables the units name, and ``units``."""
    system = _system_unit_dir()
    if system is None:
        pytest.skip("no systemd unit directory with sysinit.target on this machine")
    root = tmp_path / "root"
    shutil.copytree(system, root / "usr/lib/systemd/system", symlinks=True)
    (root / "etc/systemd/system").mkdir(parents=True)
    for name, text in units.items():
        (root / "etc/systemd/system" / name).write_text(text)
    for exe in EXECS:
        stub = root / exe.lstrip("/")
        stub.parent.mkdir(parents=True, exist_ok=True)
        stub.write_text("#!/bin/sh\n")
        stub.chmod(0o755)
    return root


def _verify(root: Path, *units: str) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, "verify", f"--root={root}", *units],
        capture_output=True,
        text=True,
        timeout=60,
    )


@needs_analyze
def test_verify_is_clean(tmp_path):
    """Verified in a scratch root: the real files, with the installed layout they expect.

    Outside a root, `verify` would (rightly) complain that /opt/apc-gateway/bin/... does
    not exist on this machine. Its exit code ignores unknown keys and bad values, so the
    output must be empty too.
    """
    root = _scratch_root(tmp_path, {u.name: u.read_text() for u in (UNIT, EMULATOR_UNIT)})
    proc = _verify(root, "apc-gateway@quadtank.service", "apc-plant-emulator@quadtank.service")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.strip() == "" and proc.stderr.strip() == "", proc.stdout + proc.stderr


@needs_analyze
def test_verify_would_report_a_broken_unit(tmp_path):
    """The check above can fail: a typo in the unit shows up in the output."""
    text = UNIT.read_text().replace("ProtectSystem=strict", "ProtectSystem=strikt")
    root = _scratch_root(tmp_path, {UNIT.name: text})
    out = _verify(root, "apc-gateway@quadtank.service")
    assert "strikt" in out.stdout + out.stderr


def _exposure(unit: Path) -> tuple[float, str]:
    assert ANALYZE is not None
    proc = subprocess.run(
        [ANALYZE, "security", "--offline=true", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    out = proc.stdout + proc.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", out)
    assert m, out
    return float(m.group(1)), out


@needs_analyze
def test_security_exposure_at_most_2():
    exposure, out = _exposure(UNIT)
    assert exposure <= MAX_EXPOSURE, out
    doc = (ROOT / "docs" / "deploy.md").read_text()
    assert f"exposure level {exposure:.1f}" in doc, f"docs/deploy.md: state {exposure:.1f}"
    exposure, out = _exposure(EMULATOR_UNIT)
    assert exposure <= MAX_EXPOSURE, out


def test_unit_settings():
    s = _settings()
    one = {k: v[-1] for k, v in s.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main"
    assert one["WatchdogSec"].endswith("s") and float(one["WatchdogSec"][:-1]) >= 4
    assert one["Restart"] in ("on-failure", "on-watchdog", "on-abnormal")
    exec_start = one["ExecStart"].split()
    assert exec_start[:2] == [EXEC, "run"]
    assert exec_start[-1] == "/etc/apc-gateway/%i.toml"
    assert "--state-dir" in exec_start and "${STATE_DIRECTORY}" in exec_start
    assert one["DynamicUser"] == "yes"
    assert one["StateDirectory"].startswith("apc-gateway")
    assert one["ConfigurationDirectory"] == "apc-gateway"
    assert one["ProtectSystem"] == "strict" and one["UMask"] == "0077"
    assert one["CapabilityBoundingSet"] == "" and one["AmbientCapabilities"] == ""
    assert set(one["RestrictAddressFamilies"].split()) <= {"AF_UNIX", "AF_INET", "AF_INET6"}
    assert s["SystemCallFilter"][0] == "@system-service"
    assert one["MemoryDenyWriteExecute"] == "yes"
