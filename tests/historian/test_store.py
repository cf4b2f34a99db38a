"""The historian's store on SQLite and on a real PostgreSQL server: writes, queries,
idempotence, stream state, gaps, retention and down-sampling (time injected)."""

from __future__ import annotations

import math

import pytest

from apc_gateway.historian.sqlite_store import SqliteStore
from apc_gateway.historian.store import Gap, Row, StoreError, StreamState

DAY = 86400.0
NOW = 1_800_000_000.0


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request, tmp_path):
    if request.param == "sqlite":
        s = SqliteStore(tmp_path / "h.sqlite")
    else:
        from apc_gateway.historian.postgres_store import PostgresStore

        dsn = request.getfixturevalue("postgres_dsn")
        s = PostgresStore(dsn)
        cur = s.conn.cursor()
        for table in ("telemetry", "events", "gaps", "streams", "loops", "meta"):
            cur.execute(f"DROP TABLE IF EXISTS {table}")
        s.conn.commit()
        s.close()
        s = PostgresStore(dsn)
    try:
        yield s
    finally:
        s.close()


def tele(seq: int, t: float, loop: str = "tank", y1: float = 1.0) -> Row:
    rec = {
        "schema": "apc-gateway/telemetry/1",
        "site": "lab",
        "loop": loop,
        "seq": seq,
        "time": t,
        "cycle": seq,
        "mode": "AUTO",
        "y": {"y1": y1},
        "ysp": {"y1": 2.0},
        "u": {"v1": 3.0},
        "quality": {"y1": "GOOD"},
        "prediction_error": {"y1": None},
        "trace_p": 1.0,
        "resets": 0,
        "latency_ms": 0.3,
        "overruns": 0,
        "dropped": 0,
    }
    return Row("telemetry", "lab", loop, 0, rec)


def event(seq: int, t: float) -> Row:
    rec = {
        "schema": "apc-gateway/event/1",
        "site": "lab",
        "loop": "tank",
        "seq": seq,
        "time": t,
        "kind": "mode_change",
        "severity": "info",
        "message": "m",
        "data": {"who": "x"},
    }
    return Row("events", "lab", "tank", 0, rec)


def test_write_query_idempotent_and_state(store):
    rows = [tele(k, NOW + k) for k in range(10)] + [event(0, NOW + 2.5)]
    state = {("lab", "tank", "telemetry"): StreamState(0, 10, NOW + 9, 123.0)}
    store.write(rows, state, [Gap("lab", "tank", "telemetry", 0, 10, 12, NOW, "lost")])
    store.write(rows[:5], state)  # a replay of what is stored: ignored
    assert store.stored_seqs("telemetry", "lab", "tank", 0) == list(range(10))
    got = store.telemetry("lab", "tank", NOW + 2, NOW + 5)
    assert [r["seq"] for r in got] == [2, 3, 4]
    assert got[0]["y"] == {"y1": 1.0} and got[0]["prediction_error"] == {"y1": None}
    assert [e["seq"] for e in store.events("lab", None, NOW, NOW + 10)] == [0]
    assert store.streams() == state
    (gap,) = store.gaps("lab", "tank")
    assert (gap.first_seq, gap.last_seq, gap.reason) == (10, 12, "lost")
    store.set_loop_info("lab", "tank", {"period_s": 1.0}, NOW)
    assert store.loop_info("lab", "tank") == {"period_s": 1.0}
    assert store.loops() == [("lab", "tank")]


def test_retention_and_downsampling_remove_what_they_should(store):
    # 10 days of telemetry, one record every 20 s for the first 2 minutes of each day
    rows = [tele(d * 10 + k, NOW - d * DAY + 20 * k) for d in range(10) for k in range(6)]
    rows += [event(d, NOW - d * DAY) for d in range(10)]
    store.write(rows, {})
    done = store.apply_retention(
        NOW + 1000, telemetry_days=5, events_days=8, downsample_after_days=2, downsample_s=60
    )
    left = store.telemetry("lab", "tank", -math.inf, math.inf)
    days = {round((NOW - r["time"]) / DAY) for r in left}
    assert days == {0, 1, 2, 3, 4}  # older than 5 days: gone
    for d in (0, 1):  # younger than 2 days: every record
        assert sum(1 for r in left if round((NOW - r["time"]) / DAY) == d) == 6
    for d in (2, 3, 4):  # older: the first of each 60 s bucket (0, 60, 120 s) => 2 + ...
        times = sorted(
            r["time"] - (NOW - d * DAY) for r in left if round((NOW - r["time"]) / DAY) == d
        )
        assert times == [0.0, 60.0], (d, times)
    assert done["telemetry"] == 5 * 6 and done["downsampled"] == 3 * 4
    assert {e["seq"] for e in store.events(None, None, -math.inf, math.inf)} == set(range(8))
    again = store.apply_retention(
        NOW + 1000, telemetry_days=5, events_days=8, downsample_after_days=2, downsample_s=60
    )
    assert again == {"telemetry": 0, "events": 0, "downsampled": 0}


def test_sqlite_errors_are_one_line(tmp_path):
    with pytest.raises(StoreError, match="does not exist"):
        SqliteStore(tmp_path / "no" / "h.sqlite")
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"not a database at all" * 100)
    with pytest.raises(StoreError, match=r"bad\.sqlite"):
        SqliteStore(bad)
