"""The gateway and the emulator under the system call filters of their units.

systemd does not run on the test machines, so the units' ``SystemCallFilter=``,
``RestrictAddressFamilies=`` and ``MemoryDenyWriteExecute=`` are rebuilt as a seccomp
filter (libseccomp, ``seccomp_sandbox.py``) from the unit files and
``systemd-analyze syscall-filter``, and both programs run under it for real: numpy,
scipy, pymodbus, Zenoh, the state file, the health file and sd_notify must all work.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from notify_support import NotifyListener, free_port, stop_process

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "deploy" / "systemd"
SANDBOX = Path(__file__).with_name("seccomp_sandbox.py")
SPEED = 20
ANALYZE = shutil.which("systemd-analyze")
FAMILIES = {"AF_UNIX": 1, "AF_INET": 2, "AF_INET6": 10, "AF_NETLINK": 16}

pytestmark = [
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="seccomp is Linux only"),
    pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed"),
    pytest.mark.skipif(ctypes.util.find_library("seccomp") is None, reason="no libseccomp"),
]


def _expand(group: str, seen: set[str] | None = None) -> set[str]:
    seen = set() if seen is None else seen
    if group in seen:
        return set()
    seen.add(group)
    assert ANALYZE is not None
    out = subprocess.run(
        [ANALYZE, "syscall-filter", "--no-pager", group],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        word = line.split("#", 1)[0].strip()
        if not word:
            continue
        calls |= _expand(word, seen) if word.startswith("@") else {word}
    return calls


def _spec(unit: Path, tmp_path: Path) -> Path:
    allow: set[str] = set()
    families: list[int] = []
    mdwe = False
    for line in unit.read_text().splitlines():
        key, _, value = line.strip().partition("=")
        if key == "SystemCallFilter":
            deny = value.startswith("~")
            names: set[str] = set()
            for word in value.lstrip("~").split():
                names |= _expand(word) if word.startswith("@") else {word}
            allow = allow - names if deny else allow | names
        elif key == "RestrictAddressFamilies":
            families = [FAMILIES[f] for f in value.split()]
        elif key == "MemoryDenyWriteExecute":
            mdwe = value == "yes"
    assert allow and families and mdwe, f"{unit.name}: filters not found"
    path = tmp_path / f"{unit.stem}.json"
    path.write_text(json.dumps({"allow": sorted(allow), "families": families, "mdwe": mdwe}))
    return path


def _sandboxed(spec: Path, *argv: str) -> list[str]:
    return [sys.executable, str(SANDBOX), str(spec), sys.executable, *argv]


def test_the_filter_is_enforced(tmp_path):
    spec = _spec(UNITS / "apc-gateway@.service", tmp_path)
    probe = (
        "import errno, mmap, os, socket\n"
        "r = []\n"
        "try: socket.socket(socket.AF_NETLINK, socket.SOCK_RAW)\n"
        "except OSError as e: r.append(e.errno == errno.EAFNOSUPPORT)\n"
        "try: os.sched_setaffinity(0, {0})\n"  # @resources
        "except OSError as e: r.append(e.errno == errno.EPERM)\n"
        "try: mmap.mmap(-1, 4096, prot=7)\n"  # read + write + exec
        "except OSError as e: r.append(e.errno == errno.EPERM)\n"
        "socket.socket(socket.AF_INET6, socket.SOCK_STREAM).close()\n"
        "print(r)\n"
    )
    proc = subprocess.run(_sandboxed(spec, "-c", probe), capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[True, True, True]"


def test_gateway_and_emulator_run_under_their_units_filters(tmp_path):
    gw_spec = _spec(UNITS / "apc-gateway@.service", tmp_path)
    emu_spec = _spec(UNITS / "apc-plant-emulator@.service", tmp_path)
    modbus, zenoh = free_port(), free_port()
    text = (ROOT / "configs" / "quadtank-modbus.toml").read_text()
    text = text.replace("port = 5020", f"port = {modbus}").replace(
        'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{zenoh}"]'
    )
    text = text.replace("every_cycles = 30", "every_cycles = 5")
    cfg = tmp_path / "tank.toml"
    cfg.write_text(text)
    state = tmp_path / "state"
    state.mkdir()
    health_file = tmp_path / "healthy"
    listener = NotifyListener()
    log = (tmp_path / "gateway.log").open("w")
    gw = emu = None
    try:
        emu = subprocess.Popen(
            _sandboxed(
                emu_spec,
                *("-m", "plant_emulators", "quadtank", "--modbus", f"127.0.0.1:{modbus}"),
                *("--speed", str(SPEED), "--noise", "0.002"),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        assert emu.stdout is not None
        assert emu.stdout.readline().startswith("ready"), "the emulator did not start"
        env = dict(os.environ, NOTIFY_SOCKET=listener.address, WATCHDOG_USEC="1000000")
        gw = subprocess.Popen(
            _sandboxed(
                gw_spec,
                *("-m", "apc_gateway.cli", "run", str(cfg), "--speed", str(SPEED)),
                *("--state-dir", str(state), "--health-file", str(health_file)),
            ),
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
        t_ready, _ = listener.wait_for("READY", timeout=20)
        listener.wait_for("WATCHDOG", since=t_ready + 0.4, timeout=3)
        assert health_file.exists()
        gw.send_signal(signal.SIGTERM)
        listener.wait_for("STOPPING", timeout=5)
        assert gw.wait(timeout=20) == 0
        emu.send_signal(signal.SIGTERM)
        assert emu.wait(timeout=10) == 0
    finally:
        stop_process(gw)
        stop_process(emu)
        listener.close()
        log.close()
    err = (tmp_path / "gateway.log").read_text()
    assert "Traceback" not in err and "ERROR" not in err, err[-3000:]
    assert (state / "quadtank.json").exists()  # persisted (thread, fsync, rename)
    assert not health_file.exists()  # removed on the way out
