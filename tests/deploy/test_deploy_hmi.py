"""``deploy/systemd/apc-hmi.service``: `systemd-analyze verify` clean, exposure <= 2.0
(like the gateway's unit), the settings it relies on; the compose service."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "systemd" / "apc-hmi.service"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed (apt-get install systemd)"
)


@needs_analyze
def test_hmi_unit_verifies_and_is_hardened(tmp_path):
    system = next(
        (
            Path(d)
            for d in ("/usr/lib/systemd/system", "/lib/systemd/system")
            if (Path(d) / "sysinit.target").exists()
        ),
        None,
    )
    if system is None:
        pytest.skip("no systemd unit directory with sysinit.target on this machine")
    root = tmp_path / "root"
    shutil.copytree(system, root / "usr/lib/systemd/system", symlinks=True)
    (root / "etc/systemd/system").mkdir(parents=True)
    (root / "etc/systemd/system" / UNIT.name).write_text(UNIT.read_text())
    exe = root / "opt/apc-gateway/bin/apc-gateway"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    proc = subprocess.run(
        [ANALYZE, "verify", f"--root={root}", UNIT.name], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and not (proc.stdout + proc.stderr).strip(), (
        proc.stdout + proc.stderr
    )
    sec = subprocess.run(
        [ANALYZE, "security", "--offline=true", "--no-pager", str(UNIT)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", sec.stdout + sec.stderr)
    assert m, sec.stdout + sec.stderr
    assert float(m.group(1)) <= 2.0, sec.stdout
    doc = (ROOT / "docs" / "deploy.md").read_text()
    assert f"HMI unit's exposure level is {float(m.group(1)):.1f}" in doc


def test_hmi_unit_settings():
    text = UNIT.read_text()
    for line in (
        "DynamicUser=yes",
        "StateDirectory=apc-hmi",
        "ProtectSystem=strict",
        "CapabilityBoundingSet=",
        "RestartPreventExitStatus=2",
        "NoNewPrivileges=yes",
        "Environment=HMI_LISTEN=127.0.0.1:8080",
        "LoadCredential=hmi-users.json:/etc/apc-gateway/hmi-users.json",
    ):
        assert f"\n{line}\n" in text, line
    assert "hmi --users %d/hmi-users.json --state-dir ${STATE_DIRECTORY}" in text


def test_compose_has_the_hmi_service():
    text = (ROOT / "deploy" / "container" / "compose.yaml").read_text()
    assert "\n  hmi:\n" in text
    block = text.split("\n  hmi:\n", 1)[1].split("\nvolumes:", 1)[0]
    for item in (
        'profiles: ["hmi"]',
        "- tcp/gateway:7447",
        "- /etc/apc-gateway/hmi/tls.crt",
        "historian-data:/var/lib/apc-historian",
        '"127.0.0.1:${APC_HMI_PORT:-8443}:8443"',
        "read_only: true",
        "cap_drop: [ALL]",
    ):
        assert item in block, item
    containerfile = (ROOT / "deploy" / "container" / "Containerfile").read_text()
    assert "['optional-dependencies']['hmi']" in containerfile
