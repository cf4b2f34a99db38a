"""Crash consistency: the real gateway process killed with SIGKILL 20 times while it saves
its state every cycle, against a real emulator process (``kill9.py``; run it with
``--kills 200`` for the benchmark). Two starts find a state file damaged on purpose.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from kill9 import run_kills, summary

from apc_gateway.runtime.persistence import FORMAT


def _truncate(path: Path) -> None:
    text = path.read_text()
    path.write_text(text[: len(text) // 2])


def _infinite_sample(path: Path) -> None:
    doc = json.loads(path.read_text())
    payload = json.loads(doc["payload"])
    payload["controller"]["sample"] = "@INF@"
    text = json.dumps(payload).replace('"@INF@"', "Infinity")
    digest = hashlib.sha256(text.encode()).hexdigest()
    path.write_text(
        json.dumps({"format": FORMAT, "loop": doc["loop"], "sha256": digest, "payload": text})
    )


DAMAGE = {6: _truncate, 13: _infinite_sample}
PLANT_TEMP = {3, 10}  # a crashed save's temp file appears before these starts


def test_every_restart_after_kill_9_warm_starts_or_cold_starts_with_one_warning(tmp_path):
    def sabotage(index: int, path: Path) -> bool:
        if index in PLANT_TEMP:
            (path.parent / f".{path.name}.planted{index}.tmp").write_text('{"format": "apc-')
        if index not in DAMAGE or not path.exists():
            return False
        DAMAGE[index](path)
        return True

    started = time.monotonic()
    restarts = run_kills(20, tmp_path, seed=20, sabotage=sabotage)
    print(summary(restarts, time.monotonic() - started))
    for r in restarts:
        print(r.line())
    assert len(restarts) == 20
    assert [r.problems for r in restarts] == [[] for _ in restarts]
    assert restarts[0].outcome == "cold"  # no file yet
    for r in restarts[1:]:
        expected = "cold-warning" if r.sabotaged else "warm"
        assert r.outcome in (expected, "killed-early"), r.line()
        assert r.state_warnings == (1 if r.outcome == "cold-warning" else 0), r.line()
    assert sum(r.sabotaged for r in restarts) == 2
    assert all(r.file_after_kill == "valid" for r in restarts)  # never absent once saved
    assert sum(r.outcome == "warm" for r in restarts) >= 10
    for index in PLANT_TEMP:  # removed by the start that found them (it is never killed early)
        assert restarts[index].stale_before >= 1
        assert restarts[index].removed == restarts[index].stale_before, restarts[index].line()
    log = (tmp_path / "gateway-000.log").read_text()
    assert (
        (  # run judges the loop file at its --speed
            "WARNING apc_gateway.cli: " + str(tmp_path / "tank.toml") + ": plant.timeout_s: 0.25 s "
            "is longer than the period (0.025 s at --speed 40): one late reply overruns the cycle "
            "and the next cycles are skipped"
        )
        in log
    )
