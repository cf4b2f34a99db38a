"""The gateway's Prometheus endpoint (``run --metrics 127.0.0.1:9108``; off by default).

Per loop (label ``loop``, plus ``site``)::

    apc_cycles_total                    cycles run
    apc_bad_cycles_total                cycles whose data or communication was bad
    apc_overruns_total                  deadlines missed (cycles that ran late)
    apc_missed_cycles_total             schedule slots skipped after overruns
    apc_covariance_resets_total         covariance resets of the estimator
    apc_comm_faults_total               communication faults (a good link that failed)
    apc_comm_failed_cycles_total        cycles whose read failed
    apc_telemetry_dropped_total         records the loop's telemetry sink dropped (per sink)
    apc_cycle_latency_seconds           histogram: read -> compute -> write of a cycle
    apc_loop_mode{mode=...}             1 for the loop's current mode, 0 for the others
    apc_loop_up                         1 while the loop communicates with its PLC

The per-cycle cost is one call of :meth:`GatewayMetrics.observe` (a bisect and a few
integer updates); everything else is read when Prometheus scrapes. The endpoint has no
authentication: it listens on a loopback address only (:func:`parse_listen` refuses any
other), and a host-level Prometheus or a reverse proxy reaches it there.
"""

from __future__ import annotations

import bisect
import ipaddress
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
)
from prometheus_client.registry import Collector

__all__ = ["LATENCY_BUCKETS_S", "GatewayMetrics", "MetricsServer", "compose", "parse_listen"]

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
"""Upper bounds (s) of the cycle latency histogram."""

_MODES = ("MONITOR", "MANUAL", "AUTO", "HOLD", "TEST")


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` of the endpoint; the host must be a loopback address.

    Raises
    ------
    ValueError
        With a one-line reason.
    """
    host, sep, port_text = text.rpartition(":")
    if not sep:
        raise ValueError(f"{text!r}: expected HOST:PORT, e.g. 127.0.0.1:9108")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{text!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536:
        raise ValueError(f"{text!r}: port must be 1..65535")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"{text!r}: {host!r} is not an IP address") from None
    if not address.is_loopback:
        raise ValueError(
            f"{text!r}: the metrics endpoint has no authentication and listens on loopback "
            "only (127.0.0.1 or ::1); scrape it there or through a reverse proxy"
        )
    return str(address), port


@dataclass
class _Loop:
    site: str
    buckets: list[int] = field(default_factory=lambda: [0] * (len(LATENCY_BUCKETS_S) + 1))
    latency_sum: float = 0.0
    count: int = 0
    comm_faults: int = 0
    comm_failed: int = 0
    comm_ok: bool = True
    base: dict[str, int] = field(default_factory=dict)  # counters of earlier loop instances
    last: dict[str, int] = field(default_factory=dict)


class GatewayMetrics(Collector):
    """Collects the per-loop metrics of a running gateway.

    Parameters
    ----------
    loops : sequence
        The running :class:`~apc_gateway.runtime.ControlLoop` objects (``run_service``'s
        ``loops_out``; a restarted loop appends a new instance: the newest counts, and the
        counters of the old one are carried over so that they never go backwards).
    """

    def __init__(self, loops: Sequence[Any]) -> None:
        self._loops = loops
        self._lock = threading.Lock()
        self._state: dict[str, _Loop] = {}

    def observe(self, name: str, status: Any) -> None:
        """After every cycle of loop `name` (``on_cycle``): latency and link edges."""
        st = self._state.get(name)
        if st is None:
            st = self._state[name] = _Loop(site="")
        latency = status.latency_ms / 1e3
        with self._lock:
            st.buckets[bisect.bisect_left(LATENCY_BUCKETS_S, latency)] += 1
            st.latency_sum += latency
            st.count += 1
            if not status.comm_ok:
                st.comm_failed += 1
                if st.comm_ok:
                    st.comm_faults += 1
            st.comm_ok = status.comm_ok

    def _newest(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for loop in list(self._loops):
            out[loop.name] = loop
        return out

    def collect(self) -> Iterator[Any]:
        """Prometheus scrape: the metric families of every loop."""
        labels = ["site", "loop"]
        fams: dict[str, CounterMetricFamily] = {
            "cycles": CounterMetricFamily("apc_cycles", "Cycles run", labels=labels),
            "bad": CounterMetricFamily(
                "apc_bad_cycles", "Cycles with bad data or failed communication", labels=labels
            ),
            "overruns": CounterMetricFamily("apc_overruns", "Deadlines missed", labels=labels),
            "missed": CounterMetricFamily(
                "apc_missed_cycles", "Schedule slots skipped after overruns", labels=labels
            ),
            "resets": CounterMetricFamily(
                "apc_covariance_resets", "Covariance resets of the estimator", labels=labels
            ),
            "faults": CounterMetricFamily(
                "apc_comm_faults", "Communication faults (a good link that failed)", labels=labels
            ),
            "failed": CounterMetricFamily(
                "apc_comm_failed_cycles", "Cycles whose read failed", labels=labels
            ),
            "dropped": CounterMetricFamily(
                "apc_telemetry_dropped",
                "Telemetry records the loop's sink dropped (shared by the loops of a sink)",
                labels=labels,
            ),
        }
        latency = HistogramMetricFamily(
            "apc_cycle_latency_seconds", "Read to write latency of a cycle", labels=labels
        )
        mode = GaugeMetricFamily(
            "apc_loop_mode", "Current mode (1) of the loop", labels=[*labels, "mode"]
        )
        up = GaugeMetricFamily(
            "apc_loop_up", "1 while the loop communicates with its PLC", labels=labels
        )
        for name, loop in sorted(self._newest().items()):
            site = loop.config.site
            st = self._state.get(name) or _Loop(site=site)
            status = loop.status
            ctrl = loop.controller
            now = {
                "cycles": status.cycles,
                # counted when a cycle ends: cycles - good_cycles would count the cycle
                # in progress and fall back afterwards (a counter must never go down)
                "bad": status.bad_cycles,
                "overruns": status.overruns,
                "missed": status.missed,
                "resets": ctrl.diagnostics.resets if ctrl is not None else 0,
            }
            with self._lock:
                if id(loop) != st.last.get("_id"):  # a restarted loop starts from 0
                    for k, v in st.last.items():
                        if k != "_id":
                            st.base[k] = st.base.get(k, 0) + v
                    st.last = {"_id": id(loop)}
                st.last.update(now)
                values = {k: st.base.get(k, 0) + v for k, v in now.items()}
                buckets = list(st.buckets)
                total = st.latency_sum
                faults, failed = st.comm_faults, st.comm_failed
            lv = [site, name]
            for key, value in values.items():
                fams[key].add_metric(lv, value)
            fams["faults"].add_metric(lv, faults)
            fams["failed"].add_metric(lv, failed)
            fams["dropped"].add_metric(lv, int(getattr(loop.sink, "dropped", 0)))
            cumulative, acc = [], 0
            for bound, n in zip((*map(str, LATENCY_BUCKETS_S), "+Inf"), buckets, strict=True):
                acc += n
                cumulative.append((bound, acc))
            latency.add_metric(lv, cumulative, total)
            for m in _MODES:
                mode.add_metric([*lv, m], 1.0 if status.mode.name == m else 0.0)
            up.add_metric(lv, 1.0 if status.comm_ok else 0.0)
        yield from fams.values()
        yield latency
        yield mode
        yield up


class MetricsServer:
    """The HTTP endpoint (``/metrics``) in a thread; :meth:`close` stops it.

    Parameters
    ----------
    metrics : GatewayMetrics
    host, port : str, int
        From :func:`parse_listen` (loopback).

    Raises
    ------
    OSError
        If the port cannot be bound.
    """

    def __init__(self, metrics: GatewayMetrics, host: str, port: int) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(metrics)
        self._server, self._thread = start_http_server(port, host, registry=self.registry)
        self.address = (host, self._server.server_port)

    def close(self) -> None:
        """Stop serving; idempotent."""
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._thread.join(5)
            self._server = None  # type: ignore[assignment]


def compose(*callbacks: Callable[[str, Any], None] | None) -> Callable[[str, Any], None] | None:
    """One ``on_cycle(name, status)`` calling each given callback in turn (``None``: none)."""
    given = [cb for cb in callbacks if cb is not None]
    if not given:
        return None
    if len(given) == 1:
        return given[0]

    def both(name: str, status: Any) -> None:
        for cb in given:
            cb(name, status)

    return both
