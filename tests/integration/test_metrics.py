"""``apc-gateway run --metrics 127.0.0.1:PORT``: a real gateway process against a real
emulator, scraped over HTTP; the counters are there and they move."""

from __future__ import annotations

import asyncio
import re
import signal
import subprocess
import sys
import urllib.request

import pytest
from conftest import CONFIGS, emulator, free_port

from apc_gateway.metrics import parse_listen

SPEED = 20.0


def _scrape(port: int) -> dict[str, float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as resp:
        text = resp.read().decode()
    out = {}
    for line in text.splitlines():
        m = re.match(r"^(apc_[a-z_]+)\{([^}]*)\} (\S+)$", line)
        if not m:
            continue
        labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(2)))
        if labels.get("loop") != "quadtank":
            continue
        extra = labels.get("mode") or labels.get("le")
        out[m.group(1) + (f"{{{extra}}}" if extra else "")] = float(m.group(3))
    return out


async def _until_scrape(port, pred, timeout=20.0):
    end = asyncio.get_running_loop().time() + timeout
    last = {}
    while asyncio.get_running_loop().time() < end:
        try:
            last = await asyncio.to_thread(_scrape, port)
            if pred(last):
                return last
        except OSError:
            pass
        await asyncio.sleep(0.1)
    raise AssertionError(f"metrics never matched: {last}")


async def test_a_scrape_during_a_run_returns_counters_that_move(tmp_path):
    mport, zport = free_port(), free_port()
    async with emulator(speed=SPEED) as emu:
        _host, port = emu.modbus_address
        text = (CONFIGS / "quadtank-modbus.toml").read_text()
        text = text.replace("port = 5020", f"port = {port}").replace(
            "tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{zport}"
        )
        cfg = tmp_path / "tank.toml"
        cfg.write_text(text)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "apc_gateway.cli",
                "run",
                str(cfg),
                "--speed",
                str(SPEED),
                "--state-dir",
                str(tmp_path / "state"),
                "--metrics",
                f"127.0.0.1:{mport}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            first = await _until_scrape(mport, lambda m: m.get("apc_cycles_total", 0) >= 5)
            assert first["apc_loop_mode{MONITOR}"] == 1.0 and first["apc_loop_up"] == 1.0
            for name in (
                "apc_bad_cycles_total",
                "apc_overruns_total",
                "apc_missed_cycles_total",
                "apc_covariance_resets_total",
                "apc_comm_faults_total",
                "apc_telemetry_dropped_total",
                "apc_cycle_latency_seconds_count",
            ):
                assert name in first, name
            # a silent PLC: failed reads, one comm fault, bad cycles; then it answers again
            emu.runner.inject("silence")
            silent = await _until_scrape(mport, lambda m: m["apc_comm_faults_total"] >= 1)
            assert silent["apc_loop_up"] == 0.0
            emu.runner.clear("all")
            back = await _until_scrape(
                mport,
                lambda m: (
                    m["apc_loop_up"] == 1.0
                    and m["apc_cycles_total"] > silent["apc_cycles_total"] + 5
                ),
            )
            assert back["apc_cycles_total"] > first["apc_cycles_total"]
            assert back["apc_bad_cycles_total"] > first["apc_bad_cycles_total"]
            assert back["apc_comm_failed_cycles_total"] >= 1
            assert (
                back["apc_cycle_latency_seconds_count"] > first["apc_cycle_latency_seconds_count"]
            )
            assert (
                back["apc_cycle_latency_seconds_bucket{+Inf}"]
                == back["apc_cycle_latency_seconds_count"]
            )
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                code = proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait(5)
        assert code == 0, proc.stderr.read().decode()[-2000:] if proc.stderr else ""


@pytest.mark.parametrize("text", ["0.0.0.0:9108", "10.0.0.5:9108", "[::]:9108"])
def test_metrics_listen_only_on_loopback(text):
    with pytest.raises(ValueError, match="loopback only"):
        parse_listen(text)


def test_metrics_addresses():
    assert parse_listen("127.0.0.1:9108") == ("127.0.0.1", 9108)
    assert parse_listen("localhost:9108") == ("127.0.0.1", 9108)
    assert parse_listen("[::1]:9108") == ("::1", 9108)
    for bad in ("9108", "127.0.0.1:x", "127.0.0.1:70000", "host:1"):
        with pytest.raises(ValueError):
            parse_listen(bad)
