"""Measure the historian store: records/s written and bytes per loop-hour (not a test).

./run python tests/historian/measure_write_rate.py
"""

import math
import os
import tempfile
import time

from apc_gateway.historian.sqlite_store import SqliteStore
from apc_gateway.historian.store import Row, StreamState

d = tempfile.mkdtemp()
path = os.path.join(d, "h.sqlite")
s = SqliteStore(path)


def rec(seq, t):
    return {
        "schema": "apc-gateway/telemetry/1",
        "site": "lab",
        "loop": "quadtank",
        "seq": seq,
        "time": t,
        "cycle": seq,
        "mode": "AUTO",
        "y": {"y1": 5.481934547424316 + 1e-3 * math.sin(seq), "y2": 3.669724702835083},
        "ysp": {"y1": 6.0, "y2": 3.67},
        "u": {"v1": 2.512345678, "v2": 2.498765432},
        "quality": {"y1": "GOOD", "y2": "GOOD"},
        "prediction_error": {"y1": 0.0012345, "y2": -0.00043},
        "trace_p": 3.2712345,
        "resets": 1,
        "latency_ms": 0.412345,
        "overruns": 0,
        "dropped": 0,
    }


N = 36000  # 10 loop-hours at 1 s
t0 = time.perf_counter()
for b in range(0, N, 1000):
    rows = [Row("telemetry", "lab", "quadtank", 0, rec(k, 1.8e9 + k)) for k in range(b, b + 1000)]
    s.write(rows, {("lab", "quadtank", "telemetry"): StreamState(0, b + 1000, 1.8e9 + b + 999)})
dt = time.perf_counter() - t0
s.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
s.close()
size = sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d))
mb = size / 1e6 / 10
print(f"sqlite: {N / dt:.0f} records/s (batches of 1000), {mb:.2f} MB per loop-hour", end="")
print(f" at a 1 s period ({size / N:.0f} B/record)")
