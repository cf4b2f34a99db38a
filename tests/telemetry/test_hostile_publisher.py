"""A hostile Zenoh peer on ``apc/**``: the console commands report and skip, never crash.

The peer (a real zenoh session listening on a free 127.0.0.1 port) publishes malformed
JSON, wrong types, payloads over 1 MiB, JSON nested too deeply and keys whose site is no
name, and answers state and replay queries with the same. ``tail``, ``record``,
``status``, ``events`` and ``historian`` connect to it as clients. Every wait is for an
outcome (a row written, a command finished), bounded only by a generous deadline.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from apc_gateway.cli import main

GOOD: dict[str, Any] = {
    "schema": "apc-gateway/telemetry/1",
    "time": 1.7e9,
    "seq": 0,
    "mode": "AUTO",
    "site": "lab",
    "loop": "t",
    "y": {"y1": 1.0},
    "ysp": {"y1": 1.0},
    "u": {"v1": 2.0},
    "quality": {"y1": "GOOD"},
}

HOSTILE: list[tuple[str, bytes, str]] = [
    ("lab", b"{not json", "not JSON: Expecting property name enclosed in double quotes"),
    ("lab", b"[1, 2]", "not a JSON object but list"),
    ("lab", b"[" * 100_000, "not JSON: nested too deeply"),
    ("lab", json.dumps({**GOOD, "big": "x" * 1_100_000}).encode(), "over 1048576 bytes"),
    ("lab", json.dumps({**GOOD, "y": "abc"}).encode(), "y: 'abc' is not an object"),
    ("lab", json.dumps({**GOOD, "y": {"y1": "x"}}).encode(), "y.y1: 'x' is not a finite number"),
    ("lab", json.dumps({**GOOD, "u": {"v1": [1]}}).encode(), "u.v1: [1] is not a finite number"),
    ("lab", json.dumps({**GOOD, "time": "now"}).encode(), "time: 'now' is not a finite number"),
    ("lab", json.dumps({**GOOD, "seq": 2**64}).encode(), "seq: 18446744073709551616 is too large"),
    ("lab", ('{"time": 1' + "0" * 400 + "}").encode(), "time: 1000000000000000000000000000000"),
    ("l\nb", json.dumps(GOOD).encode(), "invalid site name 'l\\nb'"),
    ("l\x1bb", json.dumps(GOOD).encode(), "invalid site name 'l\\x1bb'"),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Peer:
    """A hostile zenoh peer: publishes in a loop, answers state/replay queries."""

    def __init__(self) -> None:
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        config.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(config)
        self.state: bytes | None = None
        self.replay: bytes | None = None
        self._entities: list[Any] = [
            self.session.declare_queryable("apc/lab/t/state", self._on_state),
            self.session.declare_queryable("apc/lab/t/events", self._on_replay),
            self.session.liveliness().declare_token("apc/lab/t/alive"),
        ]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.seq = 0

    def _on_state(self, query: zenoh.Query) -> None:
        if self.state is not None:
            query.reply("apc/lab/t/state", self.state)

    def _on_replay(self, query: zenoh.Query) -> None:
        if self.replay is not None:
            query.reply("apc/lab/t/events", self.replay)

    def publish_forever(self, events: list[bytes] | None = None) -> None:
        """Publish every hostile payload, then one good record, until :meth:`close`."""

        def run() -> None:
            while not self._stop.is_set():
                for site, payload, _ in HOSTILE:
                    with contextlib.suppress(zenoh.ZError):
                        self.session.put(f"apc/{site}/t/telemetry", payload)
                for payload in events or []:
                    self.session.put("apc/lab/t/events", payload)
                good = {**GOOD, "seq": self.seq, "time": 1.7e9 + self.seq}
                self.session.put("apc/lab/t/telemetry", json.dumps(good).encode())
                self.seq += 1
                self._stop.wait(0.05)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        for entity in self._entities:
            with contextlib.suppress(Exception):
                entity.undeclare()
        self.session.close()


@pytest.fixture
def peer() -> Iterator[Peer]:
    p = Peer()
    try:
        yield p
    finally:
        p.close()


def test_record_skips_every_hostile_sample_and_writes_the_good_ones(peer, capsys, caplog, tmp_path):
    peer.publish_forever()
    out = tmp_path / "rec-{site}-{loop}.csv"
    argv = ["record", "*/*", "--out", str(out), "--count", "5", "--timeout", "0.5"]
    code = main([*argv, "--connect", peer.endpoint, "--json"])
    stdout, err = capsys.readouterr()
    assert "Traceback" not in err
    assert code == 1  # malformed samples were seen: reported, not fatal
    stats = json.loads(stdout)
    assert stats["malformed"] >= 1
    assert list(stats["loops"]) == ["lab/t"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec-lab-t.csv"]
    from apc_gateway.datafile import read_datafile

    df = read_datafile(tmp_path / "rec-lab-t.csv")
    assert len(df.rows) == 5 and df.column("y.y1") == [1.0] * 5
    skipped = [r.getMessage() for r in caplog.records if "malformed telemetry" in r.getMessage()]
    assert "malformed telemetry from 'lab'/'t' skipped: y: 'abc' is not an object" in skipped
    assert any("from 'l\\nb'/'t' skipped: invalid site name" in m for m in skipped), skipped
    assert not [r for r in caplog.records if r.exc_info]  # no traceback logged


def test_tail_reports_hostile_samples_and_keeps_running(peer, capsys):
    peer.publish_forever()
    code = main(["tail", "--connect", peer.endpoint, "--count", "3"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "Traceback" not in err and "\x1b" not in out
    good = [line for line in out.splitlines() if line.endswith(" ms") and "lab/t" in line]
    assert len(good) == 3
    assert "?? malformed telemetry sample from lab/t: " in out


def test_tail_json_reports_hostile_samples_on_stderr(peer, capsys):
    peer.publish_forever()
    code = main(["tail", "--connect", peer.endpoint, "--count", "3", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "Traceback" not in err
    lines = [json.loads(line) for line in out.splitlines()]
    assert [x["site"] for x in lines if x["stream"] == "telemetry"] == ["lab"] * 3
    assert "malformed telemetry sample from lab/t: " in err


@pytest.mark.parametrize(
    ("state", "line"),
    [
        (b"[1, 2]", "lab/t  ERROR  unusable state: not a JSON object but list"),
        (b"[" * 100_000, "lab/t  ERROR  unusable state: not JSON: nested too deeply"),
        (
            json.dumps({"mode": "AUTO", "signals": {"outputs": 5}}).encode(),
            "lab/t  UNUSABLE STATE: AttributeError: 'int' object has no attribute 'items'",
        ),
    ],
)
def test_status_says_a_state_is_unusable(peer, capsys, state, line):
    peer.state = state
    code = main(["status", "lab/t", "--connect", peer.endpoint, "--timeout", "2"])
    out, err = capsys.readouterr()
    assert (code, out, err) == (1, line + "\n", "")


def test_status_and_events_escape_control_characters(peer, capsys):
    peer.state = json.dumps({"mode": "AUTO\x1b[2J"}).encode()
    code = main(["status", "lab/t", "--connect", peer.endpoint, "--timeout", "2"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert out.startswith("lab/t  AUTO\\x1b[2J  ") and "\x1b" not in out
    event = {"seq": 0, "time": 1.7e9, "kind": "x\x1b[2J", "severity": "info", "message": "m\n"}
    event |= {"site": "lab", "loop": "t", "data": [1]}
    peer.replay = json.dumps(
        {
            "schema": "apc-gateway/replay/1",
            "stream": "events",
            "site": "lab",
            "loop": "t",
            "started": 1.0,
            "next_seq": 1,
            "first_seq": 0,
            "records": [event],
        }
    ).encode()
    code = main(["events", "lab/t", "--connect", peer.endpoint, "--timeout", "2"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert out.endswith("  lab/t  #0  info    x\\x1b[2J: m\\n\n") and "\x1b" not in out


def test_events_skips_a_replay_nested_too_deeply(peer, capsys, caplog):
    peer.replay = b"[" * 100_000
    code = main(["events", "lab/t", "--connect", peer.endpoint, "--timeout", "2"])
    out, err = capsys.readouterr()
    assert (code, out, err) == (0, "", "")
    assert [r.getMessage() for r in caplog.records if r.levelname == "WARNING"] == [
        "apc/lab/t/events?limit=50: replay is not JSON: nested too deeply or a number too long"
    ]


def test_historian_survives_a_hostile_publisher(peer, tmp_path):
    bad_events = [
        b"[" * 100_000,
        json.dumps({"seq": 0, "time": 1.7e9, "site": "lab", "loop": "t"}).encode(),
        json.dumps({"seq": 2**64, "time": 1.7e9, "site": "lab", "loop": "t"}).encode(),
    ]
    peer.publish_forever(bad_events)
    db = tmp_path / "h.sqlite"
    stderr = tmp_path / "stderr.log"
    cmd = [sys.executable, "-m", "apc_gateway.cli", "historian", "--db", str(db)]
    with stderr.open("wb") as err:
        proc = subprocess.Popen(
            [*cmd, "--connect", peer.endpoint, "--stats-every", "1"],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        deadline = time.monotonic() + 120
        stored = 0
        while stored < 5 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
            if db.exists():
                with contextlib.suppress(sqlite3.Error), sqlite3.connect(db) as conn:
                    stored = conn.execute("SELECT count(*) FROM telemetry").fetchone()[0]
        assert proc.poll() is None, stderr.read_text()  # still running
        assert stored >= 5, stderr.read_text()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    log = stderr.read_text()
    assert proc.returncode == 0, log
    assert "Traceback" not in log
    assert "malformed telemetry record from 'lab'/'t' ignored: " in log
    with sqlite3.connect(db) as conn:
        modes = {r[0] for r in conn.execute("SELECT DISTINCT mode FROM telemetry")}
    assert modes == {"AUTO"}
