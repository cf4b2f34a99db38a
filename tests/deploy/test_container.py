"""The image and the units for real: build, run, stop, restart (podman; root; minutes).

Marker ``container``, left out of the default run (``addopts = -m 'not container'``)::

    ./run python -m pytest -m container tests/deploy -s

Skipped when podman is missing or the user is not root (the debootstrap base and
systemd-in-a-container need root here). ``deploy/container/build.sh`` builds the image (no
registry needed); the compose file runs the emulator and the gateway in two containers
under ``podman-compose``; ``deploy/systemd/smoke.py`` boots the systemd units in a
container. Every container, volume and network made here is removed in a ``finally``.
Measured values are printed (``-s``) as ``container: ...`` lines.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "deploy" / "container" / "compose.yaml"
IMAGE = "localhost/apc-gateway:container-test"
# These VMs refuse podman's default rlimits (nofile 1048576 > the hard limit): harmless
# elsewhere.
ULIMITS = ["--ulimit", "nofile=1024:1024", "--ulimit", "nproc=4096:4096"]
HEALTHCHECK = ["CMD", "apc-gateway", "health", "--file", "/tmp/apc-gateway.health"]
HEALTHCHECK += ["--max-age", "10"]


def _why_not() -> str | None:
    if shutil.which("podman") is None:
        return "podman not found: apt-get install podman"
    if os.geteuid() != 0:
        return "needs root (the debootstrap base, systemd in a container)"
    return None


pytestmark = [
    pytest.mark.container,
    pytest.mark.timeout(2400),
    pytest.mark.skipif(_why_not() is not None, reason=str(_why_not())),
]


def say(text: str) -> None:
    print(f"container: {text}", flush=True)


def podman(*args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        ["podman", *args], capture_output=True, text=True, timeout=timeout, check=False
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"podman {' '.join(args[:3])}: {proc.returncode}: {proc.stderr}")
    return proc


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(what: str, probe: Callable[[], Any], timeout: float, every: float = 0.25) -> Any:
    end = time.monotonic() + timeout
    last: Exception | None = None
    while time.monotonic() < end:
        try:
            value = probe()
            if value:
                return value
        except (OSError, ValueError, AssertionError) as exc:
            last = exc
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what} (last: {last})")


def ctl(port: int, request: dict[str, Any]) -> dict[str, Any]:
    """One request to the emulator's control socket (published on the host's loopback)."""
    with socket.create_connection(("127.0.0.1", port), timeout=3) as s:
        s.sendall((json.dumps(request) + "\n").encode())
        answer = json.loads(s.makefile().readline())
    assert answer["ok"], answer
    return answer


def plant(port: int) -> dict[str, Any]:
    status = ctl(port, {"status": True})["status"]
    return {**status["values"], "fallback_active": status["fallback_active"]}


def logs(name: str) -> str:
    proc = podman("logs", name, check=False)
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def image(tmp_path_factory) -> dict[str, Any]:
    """The image built by build.sh (a debootstrap base here: no registry)."""
    log = tmp_path_factory.mktemp("build") / "build.log"
    t0 = time.monotonic()
    with log.open("w") as out:
        proc = subprocess.run(
            [str(ROOT / "deploy" / "container" / "build.sh"), "--tag", IMAGE],
            stdout=out,
            stderr=subprocess.STDOUT,
            timeout=1800,
            check=False,
        )
    text = log.read_text()
    assert proc.returncode == 0, text[-4000:]
    size = int(podman("image", "inspect", "--format", "{{.Size}}", IMAGE).stdout)
    info = {"build_s": round(time.monotonic() - t0, 1), "size_mb": round(size / 1e6)}
    say(text.strip().splitlines()[-1])
    say(f"image {IMAGE}: {info['size_mb']} MB, build.sh took {info['build_s']} s")
    return info


def test_image_keeps_its_healthcheck_and_runs_as_uid_10001(image):
    cfg = json.loads(podman("image", "inspect", "--format", "{{json .Config}}", IMAGE).stdout)
    health = json.loads(
        podman("image", "inspect", "--format", "{{json .HealthCheck}}", IMAGE).stdout
    )
    say(f"podman inspect HealthCheck: {health}")
    assert health["Test"] == HEALTHCHECK
    assert (health["Interval"], health["Timeout"], health["Retries"]) == (5e9, 3e9, 3)
    assert cfg["User"] == "10001:10001"
    assert cfg["Entrypoint"] == ["apc-gateway"]
    assert cfg["StopSignal"] == "SIGTERM"
    who = podman("run", "--rm", *ULIMITS, "--read-only", "--entrypoint", "id", IMAGE)
    assert who.stdout.strip() == "uid=10001(apc) gid=10001(apc) groups=10001(apc)"


CONTENTS = r"""
import importlib.util, json, os, shutil, subprocess
found = {"modules": [m for m in ("pip", "setuptools", "wheel", "ensurepip")
                     if importlib.util.find_spec(m)],
         "tools": [t for t in ("gcc", "cc", "c++", "clang", "ld", "as", "make", "pip", "pip3")
                   if shutil.which(t)],
         "test_files": [], "writable": []}
for top in ("/opt", "/usr", "/etc", "/var", "/root", "/home", "/srv"):
    for d, dirs, files in os.walk(top):
        for n in dirs:
            if n in ("tests", "test", "idle_test"):
                found["test_files"].append(os.path.join(d, n))
        for n in files:
            # (scipy.stats' _bws_test.py and the like are statistical tests: library code)
            if n.startswith(("test_", "conftest.")):
                found["test_files"].append(os.path.join(d, n))
try:
    open("/opt/apc-gateway/x", "w")
    found["writable"].append("/opt/apc-gateway")
except OSError:
    pass
found["venv_python"] = os.path.realpath("/opt/apc-gateway/bin/python")
print(json.dumps(found))
"""


def test_image_has_no_compiler_pip_or_test_files(image):
    proc = podman(
        "run", "--rm", *ULIMITS, "--read-only", "--entrypoint", "python", IMAGE, "-c", CONTENTS
    )
    found = json.loads(proc.stdout)
    say(f"contents check: {found}")
    assert found["modules"] == [], "an installer is in the image"
    assert found["tools"] == [], "a compiler or pip is in the image"
    assert found["test_files"] == []
    assert found["writable"] == []  # read-only root
    assert found["venv_python"].startswith("/usr/")


def test_demo_runs_inside_the_image(image):
    t0 = time.monotonic()
    proc = podman(
        "run",
        "--rm",
        *ULIMITS,
        "--read-only",
        "--tmpfs",
        "/tmp",
        "--workdir",
        "/tmp",
        IMAGE,
        "demo",
        "--speed",
        "50",
        "--no-plot",
        timeout=300,
    )
    wall = time.monotonic() - t0
    out = proc.stdout
    rows = re.findall(r"^(y[12])\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)$", out, re.MULTILINE)
    say(f"demo in the image: {wall:.1f} s wall; " + "; ".join(" ".join(r) for r in rows))
    assert "gateway on quadtank-modbus.toml; 580 s of plant time" in out
    assert [r[0] for r in rows] == ["y1", "y2"]
    for _, ise, _iae, _itae, overshoot, final in rows:
        assert 0 < float(ise) < 50
        assert 0 <= float(overshoot) < 25
        assert float(final) < 0.05
    assert "quadtank: stop: wrote mode = 1" in proc.stderr


class Sampler:
    """The plant's mode register and pumps at 20 Hz while something happens."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.samples: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                p = plant(self.port)
                self.samples.append(
                    {k: p[k] for k in ("mode_request", "v1", "v2")}
                    | {"fallback": p["fallback_active"]}
                )
            except (OSError, ValueError, AssertionError):
                pass
            time.sleep(0.05)

    def __enter__(self) -> Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def mode_sequence(self) -> list[int]:
        modes = [s["mode_request"] for s in self.samples]
        return [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]


def test_compose_stack_tracks_hands_back_on_podman_stop_and_warm_starts(image, tmp_path):
    compose = shutil.which("podman-compose")
    if compose is None:
        pytest.skip("podman-compose not found: apt-get install podman-compose")
    project = f"apcsmoke{os.getpid()}"
    control, zenoh = free_port(), free_port()
    env = {
        **os.environ,
        "APC_IMAGE": IMAGE,
        "APC_CONTROL_PORT": str(control),
        "APC_ZENOH_PORT": str(zenoh),
    }
    base = [compose, "-p", project, "-f", str(COMPOSE), "--podman-run-args", " ".join(ULIMITS)]
    gw, emu = f"{project}_gateway_1", f"{project}_plant_1"

    def up() -> float:
        t = time.monotonic()
        proc = subprocess.run(
            [*base, "up", "-d", "--no-build"],
            env=env,
            capture_output=True,
            text=True,
            timeout=180,
            check=False,
        )
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        return t

    try:
        t_up = up()
        wait_for(
            "the gateway's first good cycle", lambda: "had a good cycle: ready" in logs(gw), 60
        )
        ready_s = time.monotonic() - t_up
        first_log = logs(gw)
        assert "no saved state at /var/lib/apc-gateway/quadtank.json: cold start" in first_log
        wait_for(
            "`health` healthy",
            lambda: podman("healthcheck", "run", gw, check=False).returncode == 0,
            30,
        )
        healthy_s = time.monotonic() - t_up
        health = podman("inspect", "--format", "{{.State.Health.Status}}", gw).stdout.strip()
        assert health == "healthy"
        wait_for(
            "the emulator's health check",
            lambda: podman("healthcheck", "run", emu, check=False).returncode == 0,
            30,
        )
        say(f"compose up -> first good cycle {ready_s:.1f} s, healthy {healthy_s:.1f} s")

        # AUTO from the HMI (the PLC's mode register), then a setpoint step on y1
        ctl(control, {"write": {"mode_request": 2}})
        wait_for("AUTO", lambda: "mode MONITOR -> AUTO (operator request)" in logs(gw), 15)
        time.sleep(5)
        p0 = plant(control)
        assert p0["mode_request"] == 2
        y2_sp = p0["y2_sp"]
        target = round(p0["y1_sp"] + 0.5, 3)
        ctl(control, {"write": {"y1_sp": target}})
        t_step = time.monotonic()
        inside: list[float] = []

        def settled() -> bool:
            p = plant(control)
            inside.append(abs(p["y1"] - target))
            return len(inside) >= 5 and max(inside[-5:]) < 0.05

        wait_for(f"y1 within 50 mV of {target} V", settled, 120, every=1.0)
        p1 = plant(control)
        say(
            f"AUTO: y1 {p0['y1']:.3f} -> {p1['y1']:.3f} V (setpoint {target} V) within "
            f"{time.monotonic() - t_step:.0f} s; y2 {p1['y2']:.3f} V (setpoint {y2_sp:.3f})"
        )
        assert abs(p1["y2"] - y2_sp) < 0.15  # the coupled level stays at its setpoint
        assert p1["mode_request"] == 2 and not p1["fallback_active"]

        # podman stop: SIGTERM, the loop handed back, no pump switched off
        with Sampler(control) as s:
            before = plant(control)
            t_stop = time.monotonic()
            podman("stop", "-t", "20", gw, timeout=60)
            stop_s = time.monotonic() - t_stop
            time.sleep(3.0)  # beyond the emulator's 2 s heartbeat timeout
        after = plant(control)
        state = json.loads(podman("inspect", "--format", "{{json .State}}", gw).stdout)
        stopped = logs(gw)
        say(
            f"podman stop: {stop_s:.1f} s, exit {state['ExitCode']}; mode register "
            f"{s.mode_sequence()}; pumps {before['v1']:.3f}/{before['v2']:.3f} V -> "
            f"{after['v1']:.3f}/{after['v2']:.3f} V; emulator shed: "
            f"{any(x['fallback'] for x in s.samples)} ({len(s.samples)} samples)"
        )
        assert state["ExitCode"] == 0
        assert "quadtank: mode AUTO -> MANUAL (gateway stopping: loop handed back)" in stopped
        assert "quadtank: stop: wrote mode = 1" in stopped
        assert s.mode_sequence() == [2, 1] and after["mode_request"] == 1
        assert not any(x["fallback"] for x in s.samples) and not after["fallback_active"]
        assert min(x["v1"] for x in s.samples) > 0.5 and min(x["v2"] for x in s.samples) > 0.5
        assert abs(after["v1"] - before["v1"]) < 0.3 and abs(after["v2"] - before["v2"]) < 0.3
        assert after["v1_applied"] == pytest.approx(after["v1"], abs=1e-6)

        # start-up time: the stopped gateway container started again, the plant running
        readies = logs(gw).count("had a good cycle: ready")
        t_start = time.monotonic()
        podman("start", gw)
        wait_for(
            "READY after podman start",
            lambda: logs(gw).count("had a good cycle: ready") > readies,
            60,
            every=0.05,
        )
        start_ready_s = time.monotonic() - t_start
        wait_for(
            "healthy after podman start",
            lambda: podman("healthcheck", "run", gw, check=False).returncode == 0,
            30,
            every=0.05,
        )
        start_healthy_s = time.monotonic() - t_start
        say(
            f"start-up: podman start -> first good cycle {start_ready_s:.2f} s, "
            f"healthcheck passes {start_healthy_s:.2f} s"
        )
        assert start_ready_s < 20

        # a second run on the same state volume: new containers, warm start
        down = subprocess.run(
            [*base, "down"], env=env, capture_output=True, text=True, timeout=120, check=False
        )
        assert down.returncode == 0, down.stderr
        assert podman("container", "exists", gw, check=False).returncode == 1
        up()
        wait_for(
            "the second run's first good cycle", lambda: "had a good cycle: ready" in logs(gw), 60
        )
        second = logs(gw)
        assert "quadtank: warm start from /var/lib/apc-gateway/quadtank.json" in second
        say("second run: warm start from /var/lib/apc-gateway/quadtank.json (the volume)")
    finally:
        subprocess.run(
            [*base, "down", "-v"], env=env, capture_output=True, timeout=120, check=False
        )
        for c in (gw, emu):
            podman("rm", "-f", "-t", "5", c, check=False)
        podman("volume", "rm", "-f", f"{project}_gateway-state", check=False)
        podman("network", "rm", "-f", f"{project}_default", check=False)
    assert podman("volume", "exists", f"{project}_gateway-state", check=False).returncode == 1


def test_systemd_units_under_systemd_in_a_container(tmp_path):
    if shutil.which("runc") is None:
        pytest.skip("runc not found: apt-get install runc (crun fails here)")
    name = f"apc-systemd-smoke-{os.getpid()}"
    report = tmp_path / "smoke.json"
    try:
        proc = subprocess.run(
            [
                sys.executable,
                str(ROOT / "deploy" / "systemd" / "smoke.py"),
                "--name",
                name,
                "--report",
                str(report),
            ],
            capture_output=True,
            text=True,
            timeout=2000,
            check=False,
        )
    finally:
        podman("rm", "-f", "-t", "5", name, check=False)
    for line in proc.stdout.splitlines():
        say(line)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(report.read_text())
    assert all(c["ok"] for c in r["checks"]) and len(r["checks"]) == 18
    assert r["start_to_ready_s"] < 90
    assert r["restart"]["mode_register_sequence"][:2] == [2, 1]
    assert r["restart"]["min_v1"] > 0.5 and not r["restart"]["fallback_ever"]
    assert r["stop"]["mode_register_sequence"] == [2, 1]
    assert r["stop"]["after"]["v1"] == pytest.approx(r["stop"]["before"]["v1"], abs=0.3)
    assert 9.5 <= r["watchdog"]["fired_after_s"] <= 16
    assert r["journal_counts"]["stop: wrote mode = 1"] >= 2
    say(f"watchdog: {r['watchdog']}")
    for line in r["journal_audit"]:
        say(f"journal: {line}")
    assert podman("container", "exists", name, check=False).returncode == 1
