#!/usr/bin/env python3
"""The systemd units under a real systemd: a bookworm root booted in a podman container.

Builds ``deploy/systemd/smoke.Containerfile`` (apc-gateway installed in /opt/apc-gateway
the README's way, ``apc-plant-emulator@quadtank`` and ``apc-gateway@quadtank`` enabled) on
the base ``deploy/container/make-base.sh --systemd`` makes, boots it with
``podman --runtime runc run --systemd=always --network=host ... /sbin/init`` and checks,
talking to the emulator's control socket as a test bench would:

1. start: both units active, the gateway's READY (Type=notify) and STATUS (MONITOR);
2. AUTO from the PLC's mode register: STATUS says AUTO, the pumps are driven;
3. ``systemctl restart``: the loop is handed back (mode register MANUAL), no pump is
   switched off, the emulator never sheds, the new instance starts in MONITOR;
4. ``systemctl stop``: the same hand-back, exit status 0; the pumps stay where they were
   beyond the emulator's heartbeat timeout, the mode register stays MANUAL;
5. the watchdog: with the PLC silent (the emulator's ``silence`` fault) the gateway
   stops sending WATCHDOG=1, systemd stops it after ``WatchdogSec`` and restarts it; once
   the PLC answers again the new instance is READY, in MONITOR;
6. ``journalctl``: the audit lines (mode changes, "stop: wrote mode = 1", the watchdog).

Usage (root, podman, runc; about 2 minutes after the first build)::

    deploy/systemd/smoke.py [--report FILE] [--keep] [--image TAG] [--base TAG]

Exit 0 when every check passed, 1 with ``smoke: FAIL: ...`` otherwise, 2 for a missing
tool. Standard library only: it runs with the host's python3.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["Smoke", "SmokeError", "loop_file", "main"]

ROOT = Path(__file__).resolve().parents[2]
UNIT = "apc-gateway@quadtank.service"
EMULATOR = "apc-plant-emulator@quadtank.service"
LOOP = "quadtank"
T = TypeVar("T")


class SmokeError(RuntimeError):
    """A check failed; the message says which and what was seen."""


class ToolMissingError(RuntimeError):
    """A tool or a privilege the smoke test needs is not there."""


def when(value: T, ok: Callable[[T], bool]) -> T | None:
    """``value`` if ``ok(value)``, else None (a probe for :meth:`Smoke.wait`)."""
    return value if ok(value) else None


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (the container shares the host's network)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(argv: list[str], *, timeout: float = 120, check: bool = True) -> str:
    """Run a command; its stdout. Raises SmokeError with stderr when it fails."""
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)
    if check and proc.returncode != 0:
        raise SmokeError(f"{' '.join(argv[:4])}...: exit {proc.returncode}: {proc.stderr[-800:]}")
    return proc.stdout


def loop_file(modbus_port: int, zenoh_port: int) -> str:
    """``configs/quadtank-modbus.toml`` with the emulator's and Zenoh's ports replaced."""
    text = (ROOT / "configs" / "quadtank-modbus.toml").read_text()
    for old, new in (
        ("port = 5020\n", f"port = {modbus_port}\n"),
        ('"tcp/127.0.0.1:7447"', f'"tcp/127.0.0.1:{zenoh_port}"'),
    ):
        if text.count(old) != 1:
            raise SmokeError(f"configs/quadtank-modbus.toml: expected one {old!r}")
        text = text.replace(old, new)
    return text


class Smoke:
    """One smoke run: a booted container, its emulator and gateway, the checks.

    Parameters
    ----------
    image : str
        The smoke image (built by :meth:`build`).
    name : str
        The container's name.
    runtime : str
        OCI runtime for ``podman --runtime`` (runc: crun fails on cgroup v1 and rlimits on
        some VMs).
    """

    def __init__(self, image: str, name: str, runtime: str = "runc") -> None:
        self.image = image
        self.name = name
        self.runtime = runtime
        self.modbus_port = free_port()
        self.control_port = free_port()
        self.zenoh_port = free_port()
        self.report: dict[str, Any] = {"checks": []}
        self._tmp = tempfile.TemporaryDirectory(prefix="apc-systemd-smoke-")
        self.t0 = time.monotonic()

    # ------------------------------------------------------------------ plumbing
    def log(self, text: str) -> None:
        """One progress line with the time since the start."""
        print(f"smoke: [{time.monotonic() - self.t0:6.1f} s] {text}", flush=True)

    def check(self, what: str, ok: bool, seen: object) -> None:
        """Record a check; raise SmokeError when it failed."""
        self.report["checks"].append({"check": what, "ok": bool(ok), "seen": seen})
        if not ok:
            raise SmokeError(f"{what}: {seen}")
        self.log(f"ok: {what}: {seen}")

    def wait(self, what: str, probe: Callable[[], T | None], timeout: float) -> T:
        """Poll ``probe`` every 0.2 s until it returns a value other than None/False."""
        end = time.monotonic() + timeout
        last: Exception | None = None
        while time.monotonic() < end:
            try:
                value = probe()
                if value is not None and value is not False:
                    return value
            except (OSError, ValueError, SmokeError) as exc:
                last = exc
            time.sleep(0.2)
        raise SmokeError(f"timed out after {timeout:g} s waiting for {what} (last error: {last})")

    def exec(self, *argv: str, timeout: float = 60, check: bool = True) -> str:
        """Run a command inside the container."""
        return run(["podman", "exec", self.name, *argv], timeout=timeout, check=check)

    def show(self, unit: str, *props: str) -> dict[str, str]:
        """``systemctl show`` properties of a unit."""
        out = self.exec("systemctl", "show", unit, *(f"--property={p}" for p in props))
        return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)

    def ctl(self, request: dict[str, Any]) -> dict[str, Any]:
        """One request to the emulator's control socket."""
        with socket.create_connection(("127.0.0.1", self.control_port), timeout=3) as s:
            s.sendall((json.dumps(request) + "\n").encode())
            answer = json.loads(s.makefile().readline())
        if not answer.get("ok"):
            raise SmokeError(f"control socket refused {request}: {answer}")
        return answer

    def plant(self) -> dict[str, Any]:
        """The emulator's status: its values plus ``fallback_active``."""
        status = self.ctl({"status": True})["status"]
        return {**status["values"], "fallback_active": status["fallback_active"]}

    def journal(self, unit: str = UNIT) -> str:
        """The unit's journal since boot."""
        return self.exec("journalctl", "--no-pager", "-o", "cat", "-u", unit, timeout=30)

    # ------------------------------------------------------------------ setup
    def build(self, base: str) -> None:
        """Build the smoke image on ``base`` (made with make-base.sh --systemd if absent)."""
        if subprocess.run(["podman", "image", "exists", base], check=False).returncode != 0:
            self.log(f"making {base} (debootstrap, a few minutes)")
            subprocess.run(
                [str(ROOT / "deploy/container/make-base.sh"), "--systemd", base], check=True
            )
        argv = [
            "podman", "build", "--format", "docker", "--isolation", "chroot",
            "-f", "deploy/systemd/smoke.Containerfile",
            "--ignorefile", "deploy/systemd/smoke.Containerfile.dockerignore",
            "--build-arg", f"SYSTEMD_IMAGE={base}", "-t", self.image,
        ]  # fmt: skip
        cert = os.environ.get("PIP_CERT")
        if cert:
            argv += ["--secret", f"id=pip_cert,src={cert}"]
        self.log(f"building {self.image}")
        proc = subprocess.run(
            [*argv, "."], cwd=ROOT, capture_output=True, text=True, timeout=1800, check=False
        )
        if proc.returncode != 0:
            raise SmokeError(
                f"smoke image build failed: {proc.stdout[-2000:]}{proc.stderr[-2000:]}"
            )

    def boot(self) -> None:
        """Start the container with /sbin/init; the loop file and the emulator's ports."""
        tmp = Path(self._tmp.name)
        (tmp / "quadtank.toml").write_text(loop_file(self.modbus_port, self.zenoh_port))
        (tmp / "ports.conf").write_text(
            "[Service]\n"
            f'Environment="EMULATOR_ARGS=--modbus 127.0.0.1:{self.modbus_port} '
            f'--control 127.0.0.1:{self.control_port} --noise 0.002"\n'
        )
        dropin = f"/etc/systemd/system/{EMULATOR}.d/ports.conf"
        run(["podman", "rm", "-f", "-t", "5", self.name], check=False)
        self.t_boot = time.monotonic()
        run([
            "podman", "--runtime", self.runtime, "run", "-d", "--name", self.name,
            "--systemd=always", "--network=host",
            "--ulimit", "nofile=1024:1024", "--ulimit", "nproc=4096:4096",
            "-v", f"{tmp / 'quadtank.toml'}:/etc/apc-gateway/quadtank.toml:ro",
            "-v", f"{tmp / 'ports.conf'}:{dropin}:ro",
            self.image, "/sbin/init",
        ])  # fmt: skip
        self.log(
            f"booted {self.name} (Modbus {self.modbus_port}, control {self.control_port}, "
            f"Zenoh {self.zenoh_port})"
        )

    def cleanup(self, keep: bool) -> None:
        """Save the journal into the report; remove the container unless ``keep``."""
        with contextlib.suppress(SmokeError, subprocess.TimeoutExpired, OSError):
            self.report["journal"] = self.journal().splitlines()[-200:]
        if not keep:
            run(["podman", "rm", "-f", "-t", "10", self.name], check=False, timeout=60)
        self._tmp.cleanup()

    # ------------------------------------------------------------------ the checks
    def to_auto(self) -> dict[str, Any]:
        """Request AUTO through the PLC's mode register; wait until the loop drives."""
        self.ctl({"write": {"mode_request": 2}})
        status = self.wait(
            "STATUS with AUTO",
            lambda: when(self.show(UNIT, "StatusText")["StatusText"], lambda s: "AUTO" in s),
            20,
        )
        time.sleep(3)  # a few cycles of AUTO
        return {"status": status, "plant": self.plant()}

    def check_start(self) -> None:
        """Both units active; READY came (active = notified); STATUS says MONITOR."""
        booted = self.wait(
            "systemd to finish booting",
            lambda: when(
                self.exec("systemctl", "is-system-running", check=False).strip(),
                lambda s: s in ("running", "degraded"),
            ),
            120,
        )
        self.report["system_state"] = booted
        gw = self.wait(
            f"{UNIT} active (READY=1)",
            lambda: when(
                self.show(UNIT, "ActiveState", "SubState", "StatusText", "Type"),
                lambda s: s["ActiveState"] == "active",
            ),
            90,
        )
        self.report["start_to_ready_s"] = round(time.monotonic() - self.t_boot, 1)
        emu = self.show(EMULATOR, "ActiveState")
        self.check("emulator unit active", emu["ActiveState"] == "active", emu)
        self.check(
            "gateway unit Type=notify active after READY=1",
            gw["Type"] == "notify" and gw["SubState"] == "running",
            {k: gw[k] for k in ("Type", "ActiveState", "SubState")},
        )
        self.check("STATUS= reports MONITOR", "MONITOR" in gw["StatusText"], gw["StatusText"])
        self.check(
            "boot to READY (s)",
            self.report["start_to_ready_s"] < 90,
            self.report["start_to_ready_s"],
        )

    def _sample_plant(self, stop: threading.Event, out: list[dict[str, Any]]) -> None:
        while not stop.is_set():
            try:
                p = self.plant()
                out.append({k: p[k] for k in ("mode_request", "v1", "v2", "fallback_active")})
            except (OSError, ValueError, SmokeError):
                pass
            time.sleep(0.05)

    def _hand_back(self, verb: str) -> dict[str, Any]:
        """``systemctl VERB`` in AUTO while sampling the plant at 20 Hz."""
        before = self.to_auto()["plant"]
        samples: list[dict[str, Any]] = []
        stop = threading.Event()
        sampler = threading.Thread(target=self._sample_plant, args=(stop, samples), daemon=True)
        pid_before = self.show(UNIT, "MainPID")["MainPID"]
        sampler.start()
        try:
            self.exec("systemctl", verb, UNIT, timeout=90)
            time.sleep(3.0)  # beyond the emulator's 2 s heartbeat timeout
        finally:
            stop.set()
            sampler.join(5)
        after = self.plant()
        modes = [s["mode_request"] for s in samples]
        seq = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
        return {
            "pid_before": pid_before,
            "before": {k: before[k] for k in ("mode_request", "v1", "v2", "v1_applied")},
            "after": {k: after[k] for k in ("mode_request", "v1", "v2", "v1_applied")},
            "mode_register_sequence": seq,
            "min_v1": min(s["v1"] for s in samples),
            "min_v2": min(s["v2"] for s in samples),
            "fallback_ever": any(s["fallback_active"] for s in samples),
            "samples": len(samples),
        }

    def check_restart(self) -> None:
        """``systemctl restart`` in AUTO: handed back, no pump off, new instance MONITOR."""
        r = self._hand_back("restart")
        self.report["restart"] = r
        gw = self.show(UNIT, "ActiveState", "MainPID", "StatusText")
        self.check(
            "restart: a new process, active",
            gw["ActiveState"] == "active" and gw["MainPID"] != r["pid_before"],
            gw,
        )
        self.check(
            "restart: the mode register went AUTO -> MANUAL (hand-back)",
            r["mode_register_sequence"][:2] == [2, 1],
            r["mode_register_sequence"],
        )
        self.check(
            "restart: the new instance runs in MONITOR",
            "MONITOR" in gw["StatusText"],
            gw["StatusText"],
        )
        self._no_pump_off("restart", r)

    def check_stop(self) -> None:
        """``systemctl stop`` in AUTO: handed back, exit 0, pumps kept, no shed."""
        self.exec("systemctl", "start", UNIT, timeout=90)
        r = self._hand_back("stop")
        self.report["stop"] = r
        gw = self.show(UNIT, "ActiveState", "Result", "ExecMainStatus")
        self.check(
            "stop: inactive, Result=success, exit 0",
            gw["ActiveState"] == "inactive"
            and gw["Result"] == "success"
            and gw["ExecMainStatus"] == "0",
            gw,
        )
        self.check(
            "stop: the mode register reads MANUAL (1) and stays",
            r["mode_register_sequence"] == [2, 1] and r["after"]["mode_request"] == 1,
            r["mode_register_sequence"],
        )
        self._no_pump_off("stop", r)

    def _no_pump_off(self, what: str, r: dict[str, Any]) -> None:
        b, a = r["before"], r["after"]
        self.check(
            f"{what}: the pumps keep their last command (none switched off)",
            a["v1"] > 0.5
            and a["v2"] > 0.5
            and r["min_v1"] > 0.5
            and r["min_v2"] > 0.5
            and abs(a["v1"] - b["v1"]) < 0.3
            and abs(a["v2"] - b["v2"]) < 0.3,
            {
                "before": [b["v1"], b["v2"]],
                "after": [a["v1"], a["v2"]],
                "min": [r["min_v1"], r["min_v2"]],
            },
        )
        self.check(
            f"{what}: the emulator never shed to its safe output",
            not r["fallback_ever"],
            r["samples"],
        )

    def check_watchdog(self) -> None:
        """A silent PLC: no WATCHDOG=1, systemd stops and restarts the instance."""
        self.exec("systemctl", "start", UNIT, timeout=90)
        self.to_auto()
        before = self.show(UNIT, "NRestarts", "MainPID", "WatchdogUSec")
        self.check("WatchdogSec=10s", before["WatchdogUSec"] == "10s", before["WatchdogUSec"])
        self.ctl({"fault": "silence"})
        t_fault = time.monotonic()
        self.wait(
            "systemd's watchdog timeout",
            lambda: "Watchdog timeout" in self.exec("journalctl", "--no-pager", "-u", UNIT),
            40,
        )
        fired = round(time.monotonic() - t_fault, 1)
        self.wait(
            "the restart",
            lambda: int(self.show(UNIT, "NRestarts")["NRestarts"]) > int(before["NRestarts"]),
            40,
        )
        restarted = round(time.monotonic() - t_fault, 1)
        # what the PLC did meanwhile (its own rule: AUTO and a stale heartbeat -> safe output)
        silent = self.plant()
        self.ctl({"clear": "silence"})
        gw = self.wait(
            "the restarted instance READY",
            lambda: when(
                self.show(UNIT, "ActiveState", "MainPID", "StatusText", "NRestarts"),
                lambda s: s["ActiveState"] == "active",
            ),
            90,
        )
        self.report["watchdog"] = {
            "fired_after_s": fired,
            "restart_after_s": restarted,
            "plc_during_silence": {k: silent[k] for k in ("mode_request", "v1", "v2")}
            | {"shed": silent["fallback_active"]},
            **gw,
        }
        self.check("watchdog fired 10-16 s after the PLC went silent", 9.5 <= fired <= 16, fired)
        self.check(
            "the instance was restarted (NRestarts + 1, a new process)",
            int(gw["NRestarts"]) == int(before["NRestarts"]) + 1
            and gw["MainPID"] != before["MainPID"],
            gw,
        )
        self.check(
            "the restarted instance is in MONITOR", "MONITOR" in gw["StatusText"], gw["StatusText"]
        )

    def check_journal(self) -> None:
        """The audit trail in the journal."""
        text = self.journal()
        wanted = {
            "mode MONITOR -> AUTO": r"quadtank: mode MONITOR -> AUTO \(operator request\)",
            "hand-back": r"quadtank: mode AUTO -> MANUAL \(gateway stopping: loop handed back\)",
            "stop: wrote mode = 1": r"quadtank: stop: wrote mode = 1",
            "watchdog": r"Watchdog timeout \(limit 10s\)",
            "READY": r"had a good cycle: ready",
        }
        counts = {k: len(re.findall(v, text)) for k, v in wanted.items()}
        self.report["journal_counts"] = counts
        # restart, stop: two clean hand-backs (the watchdog's stop cannot write: PLC silent)
        self.check(
            "journalctl shows the audit lines",
            all(counts.values()) and counts["stop: wrote mode = 1"] >= 2,
            counts,
        )
        lines = [ln for ln in text.splitlines() if re.search("|".join(wanted.values()), ln)]
        self.report["journal_audit"] = lines


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--image", default="localhost/apc-gateway-systemd:smoke")
    ap.add_argument("--base", default="localhost/bookworm-systemd:base")
    ap.add_argument("--name", default=f"apc-systemd-smoke-{os.getpid()}")
    ap.add_argument("--runtime", default="runc", help="OCI runtime (default runc)")
    ap.add_argument("--report", type=Path, help="write the measured values here (JSON)")
    ap.add_argument("--keep", action="store_true", help="leave the container running")
    ap.add_argument("--no-build", action="store_true", help="use --image as it is")
    args = ap.parse_args(argv)
    try:
        for tool, hint in (
            ("podman", "apt-get install podman"),
            (args.runtime, "apt-get install runc"),
        ):
            if shutil.which(tool) is None:
                raise ToolMissingError(f"{tool} not found: {hint}")
        if os.geteuid() != 0:
            raise ToolMissingError("systemd in a container needs root here: run as root (sudo)")
    except ToolMissingError as exc:
        print(f"smoke: {exc}", file=sys.stderr)
        return 2
    smoke = Smoke(args.image, args.name, args.runtime)
    rc = 1
    try:
        if not args.no_build:
            smoke.build(args.base)
        smoke.boot()
        smoke.check_start()
        smoke.check_restart()
        smoke.check_stop()
        smoke.check_watchdog()
        smoke.check_journal()
        smoke.log(f"all {len(smoke.report['checks'])} checks passed")
        rc = 0
    except (SmokeError, subprocess.TimeoutExpired, subprocess.CalledProcessError) as exc:
        print(f"smoke: FAIL: {exc}", file=sys.stderr)
    finally:
        smoke.cleanup(args.keep)
        if args.report:
            args.report.write_text(json.dumps(smoke.report, indent=1, default=str))
    return rc


if __name__ == "__main__":
    sys.exit(main())
