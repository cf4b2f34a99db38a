"""``apc-gateway bench fleet``: G gateways of L loops behind one router, as separate machines.

Root only (network namespaces); otherwise it is skipped with the reason. It builds, with
``ip netns`` and veth pairs on one bridge (``10.77.0.0/24``), a namespace per "machine":
the router (``apc-gateway router``), a console (:mod:`.fleet_subscriber`), and per gateway
``g`` a gateway (``apc-gateway run`` of L loop files: the tank in AUTO at a 100 ms period,
``write_read = "fc23"`` unless ``--layout 3req``, telemetry as a Zenoh client of the
router) and its PLC cell (:mod:`.responder`, L plants). ``tc netem`` delay and loss sit on
the router's link, both directions: the WAN between the cells and the control room
(the Modbus links are not touched). Each PLC cell requests AUTO a second after its
gateway's first write, as an operator would. Half way through, the router is killed (SIGKILL) and
started again after ``--outage`` seconds.

Reported: loops seen by liveliness (and again after the restart), telemetry received
against sent (``seq`` span), gaps in ``seq`` outside and during the outage, end-to-end
age (the console's arrival time minus the record's ``time``, one clock: one kernel)
p50/p99/max outside the outage, how long after the restart every loop was seen again, and
whether any loop left AUTO. Every namespace, link and process it creates is removed at
the end, also on Ctrl-C or a failure (and leftovers of an earlier run at the start).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from apc_gateway.configs_data import QUADTANK_MODBUS, packaged_loop_file

__all__ = ["run_fleet_bench", "skip_reason"]

_PREFIX = "apcf"
_BRIDGE = f"{_PREFIX}-br"
_NET = "10.77.0"
_ROUTER_IP = f"{_NET}.1"
_SUB_IP = f"{_NET}.2"
_PORT = 7447
_SPEED = 10.0


def skip_reason() -> str | None:
    """Why the fleet bench cannot run here (None: it can)."""
    if os.geteuid() != 0:
        return "needs root (network namespaces, veth pairs, tc netem)"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"needs {tool} (apt-get install -y iproute2)"
    return None


def _sh(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, check=check)


class _Net:
    """The namespaces and links of one run; :meth:`close` removes all of them."""

    def __init__(self) -> None:
        self.namespaces: list[str] = []
        self.cleanup_leftovers()
        _sh("ip", "link", "add", _BRIDGE, "type", "bridge")
        _sh("ip", "link", "set", _BRIDGE, "up")

    @staticmethod
    def cleanup_leftovers() -> None:
        listed = _sh("ip", "netns", "list", check=False).stdout.split()
        for ns in listed:
            if ns.startswith(f"{_PREFIX}-"):
                _sh("ip", "netns", "delete", ns, check=False)
        _sh("ip", "link", "delete", _BRIDGE, check=False)

    def machine(self, name: str, ip: str) -> str:
        """A namespace ``apcf-<name>`` with ``eth0`` = ``ip``/24 on the bridge."""
        ns = f"{_PREFIX}-{name}"
        host_end = f"{_PREFIX}h{len(self.namespaces)}"
        _sh("ip", "netns", "add", ns)
        self.namespaces.append(ns)
        _sh("ip", "link", "add", host_end, "type", "veth", "peer", "name", "eth0", "netns", ns)
        _sh("ip", "link", "set", host_end, "master", _BRIDGE)
        _sh("ip", "link", "set", host_end, "up")
        _sh("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", "eth0")
        _sh("ip", "-n", ns, "link", "set", "eth0", "up")
        _sh("ip", "-n", ns, "link", "set", "lo", "up")
        return ns

    def netem(self, name: str, delay_ms: float, loss_pct: float) -> None:
        """Delay and loss on both directions of a machine's link."""
        if delay_ms <= 0 and loss_pct <= 0:
            return
        ns = f"{_PREFIX}-{name}"
        host_end = f"{_PREFIX}h{self.namespaces.index(ns)}"
        spec = ["netem"]
        if delay_ms > 0:
            spec += ["delay", f"{delay_ms}ms"]
        if loss_pct > 0:
            spec += ["loss", f"{loss_pct}%"]
        _sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root", *spec)
        _sh("tc", "qdisc", "add", "dev", host_end, "root", *spec)

    def close(self) -> None:
        for ns in reversed(self.namespaces):
            _sh("ip", "netns", "delete", ns, check=False)  # takes its veth pair with it
        self.namespaces.clear()
        _sh("ip", "link", "delete", _BRIDGE, check=False)


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt  # SIGTERM cleans up like Ctrl-C


def _spawn(ns: str, argv: list[str], **kw: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(["ip", "netns", "exec", ns, *argv], text=True, **kw)


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM, timeout: float = 15) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _loop_files(
    directory: Path, gateway: int, ports: list[int], plc_ip: str, layout: str
) -> list[Path]:
    text = packaged_loop_file(QUADTANK_MODBUS).read_text()
    text = text.replace('site = "lab"', f'site = "gw{gateway:02d}"')
    text = text.replace('host = "127.0.0.1"', f'host = "{plc_ip}"')
    if layout == "fc23":
        text = text.replace('word_order = "big"\n', 'word_order = "big"\nwrite_read = "fc23"\n', 1)
    text = text.replace(
        'mode = "peer"\nlisten = ["tcp/127.0.0.1:7447"]',
        f'mode = "client"\nconnect = ["tcp/{_ROUTER_IP}:{_PORT}"]\nlisten = []\nqueue_size = 4096',
    )
    text = text.replace('path = "state/quadtank.json"\n', "")
    files = []
    for k, port in enumerate(ports):
        body = text.replace('name = "quadtank"', f'name = "tank{k:02d}"').replace(
            "port = 5020", f"port = {port}"
        )
        path = directory / f"gw{gateway:02d}-tank{k:02d}.toml"
        path.write_text(body)
        files.append(path)
    return files


def run_fleet_bench(
    gateways: int = 10,
    loops: int = 10,
    *,
    duration_s: float = 30.0,
    outage_s: float = 3.0,
    delay_ms: float = 0.0,
    loss_pct: float = 0.0,
    layout: str = "fc23",
) -> dict[str, Any]:
    """Run the fleet once; return the figures (see the module docstring).

    Raises
    ------
    RuntimeError
        A process of the fleet did not start.
    """
    reason = skip_reason()
    if reason is not None:
        return {"skipped": reason}
    procs: list[subprocess.Popen[str]] = []
    net = _Net()
    tmp = Path(tempfile.mkdtemp(prefix="apc-fleet-"))
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        net.machine("router", _ROUTER_IP)
        net.machine("console", _SUB_IP)
        net.netem("router", delay_ms, loss_pct)
        router_argv = [sys.executable, "-m", "apc_gateway.cli", "router"]
        router_argv += ["--listen", f"tcp/{_ROUTER_IP}:{_PORT}"]
        router = _spawn(
            f"{_PREFIX}-router", router_argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        procs.append(router)
        time.sleep(1.0)
        for g in range(gateways):
            plc_ip, gw_ip = f"{_NET}.{100 + g}", f"{_NET}.{10 + g}"
            plc_ns = net.machine(f"plc{g:02d}", plc_ip)
            gw_ns = net.machine(f"gw{g:02d}", gw_ip)
            responder = _spawn(
                plc_ns,
                [
                    *(sys.executable, "-m", "apc_gateway.bench.responder"),
                    *("--count", str(loops), "--speed", str(_SPEED), "--host", plc_ip),
                    *("--request-auto", "1.0"),  # the operator puts every loop in AUTO
                ],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
            )
            procs.append(responder)
            assert responder.stdout is not None
            line = responder.stdout.readline()
            if not line:
                raise RuntimeError(f"the PLC cell of gateway {g} did not start")
            files = _loop_files(tmp, g, json.loads(line)["ports"], plc_ip, layout)
            procs.append(
                _spawn(
                    gw_ns,
                    [
                        *(sys.executable, "-m", "apc_gateway.cli", "--log-level", "WARNING"),
                        *("run", *map(str, files), "--speed", str(_SPEED)),
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=open(tmp / f"gw{g:02d}.log", "w"),  # noqa: SIM115 (closed at exit)
                )
            )
        job = {"connect": [f"tcp/{_ROUTER_IP}:{_PORT}"], "duration": duration_s}
        console = _spawn(
            f"{_PREFIX}-console",
            [sys.executable, "-m", "apc_gateway.bench.fleet_subscriber", json.dumps(job)],
            stdout=subprocess.PIPE,
        )
        procs.append(console)
        assert console.stdout is not None
        if console.stdout.readline().strip() != "ready":
            raise RuntimeError("the console did not start")
        t_start = time.time()
        time.sleep(duration_s / 2)
        t_kill = time.time()
        _stop(router, signal.SIGKILL)
        time.sleep(outage_s)
        router = _spawn(
            f"{_PREFIX}-router", router_argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        procs.append(router)
        t_restart = time.time()
        out = console.stdout.readline()
        console.wait(timeout=30)
        gateway_alive = sum(
            1
            for p in procs
            if "run" in p.args and p.poll() is None  # type: ignore[operator]
        )
        result = _figures(json.loads(out), gateways, loops, t_start, t_kill, t_restart)
        errors = []
        for log in sorted(tmp.glob("gw*.log")):
            lines = [
                ln
                for ln in log.read_text().splitlines()
                if any(w in ln for w in ("ERROR", "Error", "error", "usage", "warning"))
            ]
            errors += [f"{log.stem}: {ln[-300:]}" for ln in lines[:3]]
        result["gateway_errors"] = errors[:10]
        result.update(
            gateways=gateways,
            loops_per_gateway=loops,
            layout=layout,
            duration_s=duration_s,
            outage_s=outage_s,
            netem_delay_ms=delay_ms,
            netem_loss_pct=loss_pct,
            gateway_processes_running_at_end=gateway_alive,
        )
        return result
    finally:
        signal.signal(signal.SIGTERM, previous)
        for proc in reversed(procs):
            if proc.stdin is not None:
                with contextlib.suppress(Exception):
                    proc.stdin.close()
            _stop(proc)
        net.close()
        shutil.rmtree(tmp, ignore_errors=True)


def _figures(
    data: dict[str, Any], gateways: int, loops: int, t_start: float, t_kill: float, t_restart: float
) -> dict[str, Any]:
    expected = gateways * loops
    records: dict[str, list[list[Any]]] = data["records"]
    alive_events: list[list[Any]] = data["alive"]
    seen_before = {k for k, up, t in alive_events if up and t < t_kill}
    back = {}
    for key, up, t in alive_events:
        if up and t >= t_restart and key not in back:
            back[key] = t
    all_back_s = max(back.values()) - t_restart if len(back) >= expected else None
    t_back = t_restart + (all_back_s if all_back_s is not None else 0.0)
    received = sent = gaps_out = gaps_in = 0
    ages: list[float] = []
    left_auto = 0
    left_in_outage = 0
    not_auto_modes: dict[str, int] = {}
    for recs in records.values():
        recs.sort(key=lambda r: r[0])
        received += len(recs)
        sent += recs[-1][0] - recs[0][0] + 1
        for a, b in itertools.pairwise(recs):
            missing = b[0] - a[0] - 1
            if missing > 0:
                if a[1] <= t_back + 1.0 and b[1] >= t_kill - 0.5:
                    gaps_in += missing
                else:
                    gaps_out += missing
        for _, t_rec, t_arr, mode in recs:
            if not (t_kill - 0.5 <= t_rec <= t_back + 1.0):
                ages.append(1e3 * (t_arr - t_rec))
            if mode != "AUTO" and t_rec > t_start + 3.0:
                left_auto += 1
                not_auto_modes[mode] = not_auto_modes.get(mode, 0) + 1
                if t_kill - 0.5 <= t_rec <= t_back + 1.0:
                    left_in_outage += 1
    age = np.array(ages) if ages else np.zeros(1)
    return {
        "loops_expected": expected,
        "loops_seen_by_liveliness": len(seen_before),
        "loops_seen_after_restart": len(back),
        "all_seen_again_after_restart_s": all_back_s,
        "loops_with_telemetry": len(records),
        "telemetry_received": received,
        "telemetry_sent": sent,
        "seq_gaps_outside_outage": gaps_out,
        "seq_gaps_during_outage": gaps_in,
        "age_p50_ms": float(np.percentile(age, 50)),
        "age_p99_ms": float(np.percentile(age, 99)),
        "age_max_ms": float(age.max()),
        "records_not_in_auto": left_auto,
        "records_not_in_auto_by_mode": not_auto_modes,
        "records_not_in_auto_during_outage": left_in_outage,
    }
