"""The benchmarks' plumbing (never their timings): request mixes, fleet accounting, skips."""

from __future__ import annotations

import json

import pytest

from apc_gateway.bench.fleet import _figures, skip_reason
from apc_gateway.bench.gateway import cycle_requests
from apc_gateway.cli import main


def test_the_floor_sends_the_requests_of_a_gateway_cycle_in_each_layout() -> None:
    three = cycle_requests("3req")
    assert [(r["fc"], r["address"], r["count"]) for r in three] == [
        (3, 100, 11),  # mode, heartbeat, commands, setpoints, ack
        (4, 2, 10),  # the plant clock, y1, y2 and the applied commands
        (16, 101, 5),  # heartbeat + v1 + v2 (the mode register only when asserted)
    ]
    two = cycle_requests("fc23")
    assert [(r["fc"], r["address"], r["count"]) for r in two] == [(4, 2, 10), (23, 101, 11)]
    assert two[1]["read"] == 100 and two[1]["regs"] == three[2]["regs"]
    (one,) = cycle_requests("1req")
    assert (one["fc"], one["read"], one["count"], one["address"]) == (23, 100, 20, 101)


def test_fleet_figures_count_gaps_inside_and_outside_the_outage() -> None:
    t_kill, t_restart = 100.0, 103.0

    def rec(seq: int, t: float) -> list:
        return [seq, t, t + 0.002, "AUTO"]

    records = {
        "gw00/tank00": [rec(0, 90.0), rec(1, 90.1), rec(3, 90.3), rec(4, 99.9), rec(40, 103.6)],
        "gw00/tank01": [rec(0, 90.0), rec(1, 90.1)],
    }
    alive = [
        ["gw00/tank00", True, 89.0],
        ["gw00/tank01", True, 89.0],
        ["gw00/tank00", False, 100.5],
        ["gw00/tank00", True, 103.4],
        ["gw00/tank01", True, 103.5],
    ]
    out = _figures({"records": records, "alive": alive}, 1, 2, 89.0, t_kill, t_restart)
    assert out["loops_seen_by_liveliness"] == 2
    assert out["loops_seen_after_restart"] == 2
    assert out["all_seen_again_after_restart_s"] == pytest.approx(0.5)
    assert out["seq_gaps_outside_outage"] == 1  # seq 2, long before the kill
    assert out["seq_gaps_during_outage"] == 35  # 5..39
    assert out["telemetry_received"] == 7 and out["telemetry_sent"] == 41 + 2
    assert out["age_p50_ms"] == pytest.approx(2.0)
    assert out["records_not_in_auto"] == 0


def test_the_fleet_bench_is_skipped_with_the_reason_without_root(monkeypatch, capsys) -> None:
    monkeypatch.setattr("os.geteuid", lambda: 1000)
    assert skip_reason() == "needs root (network namespaces, veth pairs, tc netem)"
    assert main(["bench", "fleet", "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out) == {"skipped": skip_reason()}
    assert "skipped: needs root" in captured.err
