"""``apc-gateway bench gateway``: N tank loops against emulators at a 100 ms period.

For N = 1, 10, 100 it starts N quadruple-tank emulators (real Modbus TCP servers on
loopback) in a child process, runs N loops of the shipped tank file in AUTO in this
process (real Modbus clients, one real Zenoh session) for a fixed wall time and reports:

* read->compute->write latency per cycle, p50 and p99 (ms): from the start of the read to
  the end of the write, as the loop measures it;
* schedule jitter p99 (ms): how late cycles start after their absolute deadline;
* missed cycles: deadline slots skipped because a cycle overran;
* CPU share of this process (CPU seconds / wall seconds; 1.0 = one core);
* and, in the same run against the same server, the raw Modbus round trip: a bare socket
  sending a hand-made "read input registers" frame and waiting for the answer (p50, ms),
  paced at the loop period during the measurement (``raw_rtt_p50_ms``: each request pays
  the same process wake-ups a cycle's requests pay) and back to back before it.

Loops are started at staggered phases (loop k of N begins k/N of a period late), so N
loops spread their requests over the period instead of all firing at once.
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from apc_gateway.app import LoopSpec, run_service
from apc_gateway.config import load_loop_config
from apc_gateway.configs_data import QUADTANK_MODBUS, packaged_loop_file
from apc_gateway.runtime import ControlLoop, LoopStatus

__all__ = ["GatewayRun", "raw_modbus_rtt_ms", "run_gateway_bench"]

_CONFIG = packaged_loop_file(QUADTANK_MODBUS)  # configs/quadtank-modbus.toml, packaged


@dataclass(frozen=True)
class GatewayRun:
    """Figures of one run (times in ms)."""

    loops: int
    period_ms: float
    latency_p50_ms: float
    latency_p99_ms: float
    jitter_p99_ms: float
    missed_cycles: int
    cpu_share: float
    raw_rtt_p50_ms: float
    raw_rtt_back_to_back_p50_ms: float
    requests_per_cycle: float
    cycles: int

    def as_json(self) -> dict[str, float | int]:
        """The JSON object of this run."""
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def raw_modbus_rtt_ms(
    host: str,
    port: int,
    requests: int = 500,
    *,
    pace_s: float = 0.0,
    stop: threading.Event | None = None,
) -> float:
    """Median round trip (ms) of a bare Modbus TCP "read input registers 4-7" request.

    ``pace_s`` waits between requests (a loop's period makes each request find both
    processes asleep, which costs wake-up latency that back-to-back requests do not pay);
    ``stop`` ends the series early.
    """
    with socket.create_connection((host, port), timeout=2.0) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        times = []
        for tid in range(1, requests + 1):
            if stop is not None and stop.is_set():
                break
            # MBAP: transaction id, protocol 0, length 6, unit 1; PDU: fc 4, address 4, count 4
            frame = struct.pack(">HHHBBHH", tid & 0xFFFF, 0, 6, 1, 4, 4, 4)
            t0 = time.perf_counter()
            sock.sendall(frame)
            need, got = 9 + 8, b""
            while len(got) < need:
                chunk = sock.recv(need - len(got))
                if not chunk:
                    raise ConnectionError("server closed the connection")
                got += chunk
            times.append(time.perf_counter() - t0)
            if struct.unpack(">H", got[:2])[0] != tid & 0xFFFF:
                raise ConnectionError("transaction id mismatch")
            if pace_s:
                time.sleep(pace_s)
    return 1e3 * float(np.median(times[len(times) // 10 :]))


async def _one_run(count: int, duration_s: float, telemetry: bool, zenoh_port: int) -> GatewayRun:
    speed = 10.0  # the tank file's 1 s period runs every 100 ms
    host_proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "apc_gateway.bench.emulator_host",
            "--count",
            str(count),
            "--speed",
            str(speed),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert host_proc.stdout is not None
        line = await asyncio.to_thread(host_proc.stdout.readline)
        if not line:
            raise RuntimeError("the emulator host did not start")
        ports = json.loads(line)["ports"]
        raw_b2b = raw_modbus_rtt_ms("127.0.0.1", ports[0])
        base = load_loop_config(_CONFIG)
        specs = []
        for k, port in enumerate(ports):
            cfg = base.model_copy(
                update={
                    "name": f"tank{k:03d}",
                    "plant": base.plant.model_copy(update={"port": port}),
                    "mode": base.mode.model_copy(update={"initial": "AUTO"}),
                    "persistence": base.persistence.model_copy(update={"path": None}),
                    "telemetry": base.telemetry.model_copy(
                        update={
                            "enabled": telemetry,
                            "listen": [f"tcp/127.0.0.1:{zenoh_port}"],
                            "queue_size": 10000,
                        }
                    ),
                }
            )
            specs.append(LoopSpec(cfg, _CONFIG))
        latency: list[float] = []
        jitter: list[float] = []
        loops: list[ControlLoop] = []
        warm = {"done": False}

        def on_cycle(_: str, st: LoopStatus) -> None:
            if warm["done"]:
                latency.append(st.latency_ms)
                jitter.append(st.jitter_ms)

        stop = asyncio.Event()
        task = asyncio.create_task(
            run_service(
                specs,
                stop=stop,
                speed=speed,
                telemetry=telemetry,
                on_cycle=on_cycle,
                loops_out=loops,
            )
        )
        await asyncio.sleep(2.0)  # connect and settle; not measured
        warm["done"] = True
        missed0 = sum(lp.status.missed for lp in loops)
        requests0 = sum(lp.adapter.stats.requests for lp in loops)  # type: ignore[attr-defined]
        probe_stop = threading.Event()
        # the bare-socket probe runs during the measurement, paced like a loop, against
        # the first loop's server (in its own thread: its blocking waits cost no CPU here)
        probe = asyncio.create_task(
            asyncio.to_thread(
                raw_modbus_rtt_ms,
                "127.0.0.1",
                ports[0],
                100_000,
                pace_s=base.period_s / speed,
                stop=probe_stop,
            )
        )
        cpu0, wall0 = time.process_time(), time.perf_counter()
        await asyncio.sleep(duration_s)
        cpu1, wall1 = time.process_time(), time.perf_counter()
        probe_stop.set()
        raw = await probe
        missed = sum(lp.status.missed for lp in loops) - missed0
        requests = sum(lp.adapter.stats.requests for lp in loops) - requests0  # type: ignore[attr-defined]
        stop.set()
        await task
        return GatewayRun(
            loops=count,
            period_ms=1e3 / speed * base.period_s,
            latency_p50_ms=float(np.percentile(latency, 50)),
            latency_p99_ms=float(np.percentile(latency, 99)),
            jitter_p99_ms=float(np.percentile(jitter, 99)),
            missed_cycles=int(missed),
            cpu_share=(cpu1 - cpu0) / (wall1 - wall0),
            raw_rtt_p50_ms=raw,
            raw_rtt_back_to_back_p50_ms=raw_b2b,
            requests_per_cycle=requests / max(len(latency), 1),
            cycles=len(latency),
        )
    finally:
        if host_proc.stdin is not None:
            host_proc.stdin.close()
        try:
            host_proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            host_proc.kill()
            host_proc.wait()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_gateway_bench(
    counts: tuple[int, ...] = (1, 10, 100), duration_s: float = 15.0, telemetry: bool = True
) -> list[GatewayRun]:
    """Run the benchmark for each loop count (a fresh emulator host per count)."""
    return [asyncio.run(_one_run(n, duration_s, telemetry, _free_port())) for n in counts]
