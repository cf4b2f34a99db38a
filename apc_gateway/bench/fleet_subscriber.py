"""The console of ``bench fleet``: a Zenoh client of the router that watches every loop.

``python -m apc_gateway.bench.fleet_subscriber '<json>'`` (``{"connect": [...],
"duration": s}``) subscribes to the telemetry and liveliness of every loop through the
router, prints ``ready`` once subscribed and after ``duration`` seconds one JSON line:
per loop the ``seq``, ``time`` (the loop's wall clock), arrival time and ``mode`` of every
record received, and every liveliness change with its time.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any

from apc_gateway.telemetry.zenoh_sink import ZenohListener, ZenohSettings

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Run the job given as one JSON argument; print the result as one JSON line."""
    job = json.loads((sys.argv[1:] if argv is None else argv)[0])
    lock = threading.Lock()
    records: dict[str, list[tuple[int, float, float, str]]] = {}
    alive: list[tuple[str, bool, float]] = []

    def on_record(stream: str, site: str, loop: str, payload: bytes) -> None:
        now = time.time()
        if stream != "telemetry":
            return
        rec = json.loads(payload)
        key = f"{site}/{loop}"
        with lock:
            records.setdefault(key, []).append((rec["seq"], rec["time"], now, rec["mode"]))

    def on_alive(site: str, loop: str, up: bool) -> None:
        with lock:
            alive.append((f"{site}/{loop}", up, time.time()))

    settings = ZenohSettings(mode="client", connect=tuple(job["connect"]), listen=())
    deadline = time.time() + 60
    while True:
        try:
            listener = ZenohListener(settings, on_record, on_alive)
            break
        except Exception:
            if time.time() > deadline:
                raise
            time.sleep(0.2)
    print("ready", flush=True)
    try:
        time.sleep(float(job["duration"]))
    finally:
        listener.close()
    with lock:
        out: dict[str, Any] = {"records": records, "alive": alive}
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
