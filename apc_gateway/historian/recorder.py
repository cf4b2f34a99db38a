"""The historian's recorder: subscribe, detect gaps by ``seq``, fill them by replay, store.

One writer thread does everything that touches the store or blocks: zenoh callbacks only
queue the payloads. For each stream (site, loop, telemetry|events) the recorder expects
``seq`` to go up by one:

* the next ``seq``: stored;
* a jump: the missing records are asked of the gateway's replay buffer
  (:mod:`apc_gateway.telemetry.replay`); what it no longer has is recorded in ``gaps``
  with the reason (dropped at the source, or older than the buffer);
* a lower ``seq`` newer than anything stored: the gateway restarted; a new *epoch* of the
  stream begins (its records from 0 are asked of the replay buffer);
* a lower ``seq`` otherwise: a record already stored (a replay overlapping the live
  stream), ignored.

On start the recorder loads every stream's state from the store and asks all gateways for
their replay buffers, so the records published while it was down are stored (or reported
as a gap): nothing is lost silently across its own restart. A replay document from a
gateway whose sink started at another time than the one last seen means the gateway
restarted meanwhile: the end of the previous stream is reported as a gap (``last_seq``
``-1``: unknown).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from apc_gateway.telemetry.records import (
    PayloadError,
    decode_record,
    event_problem,
    telemetry_problem,
)
from apc_gateway.telemetry.replay import Replay

from .store import Gap, Row, SqlStore, StoreError, StreamState

__all__ = ["FabricLike", "Recorder", "RecorderStats", "RetentionPolicy"]

_log = logging.getLogger(__name__)

_Key = tuple[str, str, str]  # site, loop, stream


class FabricLike(Protocol):
    """What the recorder needs of :class:`apc_gateway.console.fabric.Fabric`."""

    def subscribe(self, site: Any, loop: Any, on_record: Any, on_alive: Any = None) -> Any:
        """Subscribe to telemetry and events."""
        ...

    def replay(self, stream: str, site: Any, loop: Any, **kw: Any) -> list[Replay]:
        """The gateways' replay buffers."""
        ...

    def get_state(self, site: Any, loop: Any, **kw: Any) -> list[Any]:
        """State replies."""
        ...


@dataclass(frozen=True)
class RetentionPolicy:
    """How long the historian keeps what (``None``: forever).

    Attributes
    ----------
    telemetry_days, events_days : float or None
    downsample_after_days : float or None
        Telemetry older than this keeps one record per `downsample_s`.
    downsample_s : float
    every_s : float
        How often (wall s) the policy is applied.
    """

    telemetry_days: float | None = 90.0
    events_days: float | None = 730.0
    downsample_after_days: float | None = 7.0
    downsample_s: float = 60.0
    every_s: float = 3600.0


@dataclass
class RecorderStats:
    """Counters since the recorder started."""

    received: int = 0
    stored: int = 0
    replayed: int = 0
    duplicates: int = 0
    malformed: int = 0
    queue_dropped: int = 0
    gaps: int = 0
    restarts: int = 0
    flushes: int = 0
    write_errors: int = 0
    flush_s: list[float] = field(default_factory=list)


class Recorder:
    """Record every loop's telemetry and events into a store.

    Parameters
    ----------
    store : SqlStore
    fabric : FabricLike
        An open client session (:class:`~apc_gateway.console.fabric.Fabric`).
    batch : int
        Rows per transaction at most.
    flush_s : float
        Longest time (s) a received record waits before it is committed.
    retention : RetentionPolicy, optional
        Applied at start and every ``retention.every_s``; ``None``: keep everything.
    queue_size : int
        Records waiting for the writer; more are dropped (and then replayed or reported
        as a gap like any loss).
    clock : callable
        Wall clock (unix s) for gap times and retention ages (injectable).
    """

    def __init__(
        self,
        store: SqlStore,
        fabric: FabricLike,
        *,
        batch: int = 1000,
        flush_s: float = 0.25,
        retention: RetentionPolicy | None = None,
        queue_size: int = 100_000,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.store = store
        self.fabric = fabric
        self.batch = batch
        self.flush_s = flush_s
        self.retention = retention
        self.clock = clock
        self.stats = RecorderStats()
        self._queue: queue.Queue[tuple[str, str, str, bytes]] = queue.Queue(queue_size)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sub: Any = None
        self._states: dict[_Key, StreamState] = {}
        self._rows: list[Row] = []
        self._gaps: list[Gap] = []
        self._known_loops: set[tuple[str, str]] = set()
        self._last_flush = time.monotonic()
        self._next_retention = 0.0
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ lifetime
    def start(self) -> None:
        """Load the streams, subscribe, catch up from the replay buffers, start writing."""
        self._states = self.store.streams()
        self._sub = self.fabric.subscribe(None, None, self._on_record)
        self._thread = threading.Thread(target=self._run, name="apc-historian", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop receiving, write what was received, stop the thread."""
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                _log.error("the historian's writer did not stop within %.0f s", timeout)

    @property
    def running(self) -> bool:
        """Whether the writer thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def _on_record(self, stream: str, site: str, loop: str, payload: bytes) -> None:
        """Zenoh thread: queue, never block."""
        try:
            self._queue.put_nowait((stream, site, loop, payload))
        except queue.Full:
            self.stats.queue_dropped += 1

    # -------------------------------------------------------------- the writer
    def _run(self) -> None:
        try:
            self._catch_up()
            self._flush()
            while True:
                try:
                    item = self._queue.get(timeout=self.flush_s / 2)
                except queue.Empty:
                    item = None
                    if self._stop.is_set():
                        break
                if item is not None:
                    self._take(*item)
                if len(self._rows) >= self.batch or (
                    time.monotonic() - self._last_flush >= self.flush_s
                ):
                    self._flush()
                self._maybe_retain()
            self._flush()
        except BaseException as exc:  # logged; the CLI exits non-zero
            self.error = exc
            _log.exception("the historian's writer failed")

    def _take(self, stream: str, site: str, loop: str, payload: bytes) -> None:
        self.stats.received += 1
        try:
            rec = decode_record(payload)
            problem = _problem(stream, rec)
            if problem is not None:
                raise PayloadError(problem)
            if rec.get("site") != site or rec.get("loop") != loop:
                raise PayloadError("site or loop do not match the key")
        except PayloadError as exc:
            self.stats.malformed += 1
            if self.stats.malformed == 1:
                _log.warning("malformed %s record from %r/%r ignored: %s", stream, site, loop, exc)
            return
        if (site, loop) not in self._known_loops:
            self._known_loops.add((site, loop))
            self._remember_loop(site, loop)
        self._accept((site, loop, stream), rec, live=True)

    def _accept(self, key: _Key, rec: dict[str, Any], *, live: bool) -> None:
        seq, t = rec["seq"], float(rec["time"])
        st = self._states.get(key)
        if st is None:
            st = self._states[key] = StreamState(epoch=0, next_seq=0, last_time=-math.inf)
            if live and seq > 0:
                self._fill(key, st, upto=seq, first_contact=True)
        if seq >= st.next_seq:
            if seq > st.next_seq and live:
                self._fill(key, st, upto=seq)
            if seq > st.next_seq:
                self._gap(key, st.epoch, st.next_seq, seq - 1, "missing from the stream")
            self._store(key, st, rec)
            return
        if t > st.last_time:  # a lower seq, newer than anything stored: a new stream
            self.stats.restarts += 1
            _log.warning(
                "%s/%s %s: seq went back from %d to %d: the gateway restarted (epoch %d)",
                *key,
                st.next_seq - 1,
                seq,
                st.epoch + 1,
            )
            st.epoch += 1
            st.next_seq = 0
            st.started = None
            if live and seq > 0:
                self._fill(key, st, upto=seq)
            if seq > st.next_seq:
                self._gap(key, st.epoch, st.next_seq, seq - 1, "missing after a gateway restart")
            self._store(key, st, rec)
            return
        self.stats.duplicates += 1  # already stored (a replay overlapping the live stream)

    def _store(self, key: _Key, st: StreamState, rec: dict[str, Any]) -> None:
        site, loop, stream = key
        self._rows.append(Row(stream, site, loop, st.epoch, rec))
        st.next_seq = rec["seq"] + 1
        st.last_time = max(st.last_time, float(rec["time"]))

    def _gap(self, key: _Key, epoch: int, first: int, last: int, reason: str) -> None:
        site, loop, stream = key
        self.stats.gaps += 1
        span = f"{first}..{last}" if last >= 0 else f"{first}..(unknown)"
        _log.warning("%s/%s %s: records %s lost: %s", site, loop, stream, span, reason)
        self._gaps.append(Gap(site, loop, stream, epoch, first, last, self.clock(), reason))

    # ------------------------------------------------------------------ replay
    def _fill(self, key: _Key, st: StreamState, *, upto: int, first_contact: bool = False) -> None:
        """Ask the gateway for records ``st.next_seq .. upto - 1`` and store them."""
        site, loop, stream = key
        try:
            replays = self.fabric.replay(stream, site, loop, after=st.next_seq - 1, timeout=2.0)
        except RuntimeError as exc:
            _log.warning("%s/%s %s: replay failed: %s", site, loop, stream, exc)
            replays = []
        for rep in replays:
            self._apply(key, st, rep, upto=upto, first_contact=first_contact)
        if st.next_seq < upto:
            why = (
                "published before the historian first subscribed and no longer buffered"
                if first_contact
                else "not in the gateway's replay buffer (dropped at the source, or older "
                "than the buffer)"
            )
            self._gap(key, st.epoch, st.next_seq, upto - 1, why)
            st.next_seq = upto

    def _apply(
        self,
        key: _Key,
        st: StreamState,
        rep: Replay,
        *,
        upto: int | None,
        first_contact: bool = False,
    ) -> None:
        """Store a replay's records that the stream misses (up to `upto`, exclusive)."""
        if st.started is not None and rep.started != st.started:
            if st.next_seq > 0:
                self._gap(
                    key,
                    st.epoch,
                    st.next_seq,
                    -1,
                    "the gateway restarted meanwhile: the end of its previous stream is unknown",
                )
            self.stats.restarts += 1
            st.epoch += 1
            st.next_seq = 0
            st.last_time = -math.inf
        st.started = rep.started
        usable = []
        for rec in rep.records:
            problem = _problem(key[2], rec)
            if problem is None:
                usable.append(rec)
                continue
            self.stats.malformed += 1
            _log.warning("%s/%s %s: replayed record ignored: %s", *key, problem)
        for rec in sorted(usable, key=lambda r: r["seq"]):
            seq = rec["seq"]
            if seq < st.next_seq or (upto is not None and seq >= upto):
                continue
            if seq > st.next_seq:
                reason = (
                    "published before the historian first subscribed and no longer buffered"
                    if first_contact and st.next_seq == 0
                    else "not in the gateway's replay buffer (dropped at the source, or "
                    "older than the buffer)"
                )
                self._gap(key, st.epoch, st.next_seq, seq - 1, reason)
            self.stats.replayed += 1
            self._store(key, st, rec)

    def _catch_up(self) -> None:
        """At start: every gateway's replay buffers, against the stored streams."""
        for stream in ("telemetry", "events"):
            try:
                replays = self.fabric.replay(stream, None, None, timeout=2.0)
            except RuntimeError as exc:
                _log.warning("catching up %s failed: %s", stream, exc)
                continue
            for rep in replays:
                key = (rep.site, rep.loop, stream)
                st = self._states.get(key)
                new = st is None
                if st is None:
                    st = self._states[key] = StreamState(0, 0, -math.inf, None)
                self._apply(key, st, rep, upto=None, first_contact=new)
                if (rep.site, rep.loop) not in self._known_loops:
                    self._known_loops.add((rep.site, rep.loop))
                    self._remember_loop(rep.site, rep.loop)
        n = sum(1 for r in self._rows)
        if n:
            _log.info("caught up %d records from the gateways' replay buffers", n)

    def _remember_loop(self, site: str, loop: str) -> None:
        """Keep a loop's units and limits from its state (the export's header)."""
        try:
            replies = self.fabric.get_state(site, loop, timeout=1.0)
        except RuntimeError as exc:
            _log.debug("state of %s/%s unavailable: %s", site, loop, exc)
            return
        for reply in replies:
            if reply.state is None:
                continue
            info = {
                "limits": reply.state.get("signals") or {},
                "period_s": reply.state.get("period_s"),
            }
            try:
                self.store.set_loop_info(site, loop, info, self.clock())
            except StoreError as exc:
                _log.warning("%s", exc)

    # ---------------------------------------------------------------- writing
    def _flush(self) -> None:
        self._last_flush = time.monotonic()
        if not self._rows and not self._gaps:
            return
        rows, gaps = self._rows, self._gaps
        states = {k: StreamState(**vars(v)) for k, v in self._states.items()}
        t0 = time.perf_counter()
        try:
            self.store.write(rows, states, gaps)
        except StoreError as exc:
            self.stats.write_errors += 1
            if self.stats.write_errors == 1 or self.stats.write_errors % 100 == 0:
                _log.error("%s (keeping %d rows to retry)", exc, len(rows))
            if len(rows) > 50 * self.batch:  # the database is gone for long: keep memory bounded
                raise
            return
        if self.stats.write_errors:
            _log.info("writing again after %d failed attempts", self.stats.write_errors)
            self.stats.write_errors = 0
        self.stats.flushes += 1
        self.stats.stored += len(rows)
        self.stats.flush_s.append(time.perf_counter() - t0)
        del self.stats.flush_s[:-1000]
        self._rows, self._gaps = [], []

    def _maybe_retain(self) -> None:
        policy = self.retention
        if policy is None or time.monotonic() < self._next_retention:
            return
        self._next_retention = time.monotonic() + policy.every_s
        self._flush()
        try:
            done = self.store.apply_retention(
                self.clock(),
                telemetry_days=policy.telemetry_days,
                events_days=policy.events_days,
                downsample_after_days=policy.downsample_after_days,
                downsample_s=policy.downsample_s,
            )
        except StoreError as exc:
            _log.error("%s", exc)
            return
        if any(done.values()):
            _log.info("retention: %s", ", ".join(f"{k} {v}" for k, v in done.items()))


def _problem(stream: str, rec: dict[str, Any]) -> str | None:
    """Why a record cannot be stored (the columns need seq, time, mode/kind/severity)."""
    if stream != "telemetry":
        return event_problem(rec)
    problem = telemetry_problem(rec)
    if problem is None and rec.get("seq") is None:
        problem = "seq: missing"
    if problem is None and not isinstance(rec.get("mode"), str):
        problem = f"mode: {rec.get('mode')!r} is not text"
    return problem
