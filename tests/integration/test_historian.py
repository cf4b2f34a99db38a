"""The historian end to end: two tank loops at speed 20 for 10 minutes of plant time, the
historian (a real ``apc-gateway historian`` process, SQLite and PostgreSQL) restarted in
the middle; every ``seq`` stored once, nothing lost, time-range queries return what was
published; ``apc-gateway export`` writes the data file."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from conftest import CONFIGS, Subscriber, emulator, free_port, loop_config, plant_time, until

from apc_gateway.app import LoopSpec, run_service
from apc_gateway.datafile import read_datafile

SPEED = 20.0
PLANT_S = 600.0


def _historian(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "apc_gateway.cli", "--log-level", "INFO", "historian", *args],
        stdout=subprocess.DEVNULL,
        stderr=log.open("ab"),
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def _stop(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


async def _wait_log(log: Path, text: str, count: int = 1, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while log.read_text(errors="replace").count(text) < count:
        if time.monotonic() > end:
            raise AssertionError(f"{log}: no {text!r} within {timeout} s:\n{log.read_text()}")
        await asyncio.sleep(0.05)


@pytest.fixture(scope="module")
def backends(request, tmp_path_factory):
    """SQLite always; PostgreSQL when the server binaries are installed."""
    out = {"sqlite": ["--db", str(tmp_path_factory.mktemp("hist") / "h.sqlite")]}
    try:
        out["postgresql"] = ["--postgres", request.getfixturevalue("postgres_dsn")]
    except pytest.skip.Exception as exc:
        out["postgresql"] = exc  # the postgresql test skips with this reason
    return out


@pytest.fixture(scope="module")
def run(backends, tmp_path_factory):
    """Run the scenario once for every available backend; return what was published."""
    return asyncio.run(_scenario(backends, tmp_path_factory.mktemp("logs")))


async def _scenario(backends, logs: Path):
    zport = free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    args = {k: v for k, v in backends.items() if isinstance(v, list)}
    stop = asyncio.Event()
    published: dict[str, Subscriber] = {}
    result: dict[str, object] = {"logs": {}}
    async with emulator(speed=SPEED, seed=1) as e1, emulator(speed=SPEED, seed=2) as e2:
        specs = []
        for name, emu in (("tank1", e1), ("tank2", e2)):
            cfg = loop_config("quadtank-modbus.toml", emu, zenoh_port=zport)
            specs.append(LoopSpec(cfg.model_copy(update={"name": name}), CONFIGS / f"{name}.toml"))
        state = tempfile.TemporaryDirectory(prefix="apc-state-")
        task = None
        try:
            task = asyncio.create_task(
                run_service(specs, stop=stop, speed=SPEED, state_dir=Path(state.name))
            )
            # the gateway listens; the historians and a reference subscriber connect
            await asyncio.sleep(0.3)
            for stream in ("telemetry", "events"):
                published[stream] = Subscriber(zport, f"apc/*/*/{stream}")
            for name, a in args.items():
                log = logs / f"{name}.log"
                result["logs"][name] = log
                procs[name] = _historian([*a, "--connect", ep, "--stats-every", "5"], log)
            for name in args:
                await _wait_log(logs / f"{name}.log", "historian recording")
            t0 = plant_time(e1)
            await until(lambda: plant_time(e1) > t0 + PLANT_S / 2, 60, "half the run")
            for name, proc in procs.items():  # restart the historians in the middle
                assert _stop(proc) == 0, (logs / f"{name}.log").read_text()
            await asyncio.sleep(1.0)  # 20 plant seconds pass without a historian
            for name, a in args.items():
                procs[name] = _historian([*a, "--connect", ep], logs / f"{name}.log")
            for name in args:
                await _wait_log(logs / f"{name}.log", "historian recording", count=2)
            await until(lambda: plant_time(e1) > t0 + PLANT_S, 60, "the whole run")
            stop.set()
            await asyncio.wait_for(task, 15)
            task = None
            await asyncio.sleep(1.0)  # the last records reach the historians
        finally:
            stop.set()
            if task is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(task, 15)
            for proc in procs.values():
                result.setdefault("codes", []).append(_stop(proc))
            for sub in published.values():
                sub.close()
            state.cleanup()
    result["published"] = {k: list(v.records) for k, v in published.items()}
    return result


def _store(backends, name):
    spec = backends[name]
    if not isinstance(spec, list):
        pytest.skip(str(spec))
    if name == "sqlite":
        from apc_gateway.historian.sqlite_store import SqliteStore

        return SqliteStore(spec[1])
    from apc_gateway.historian.postgres_store import PostgresStore

    return PostgresStore(spec[1])


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_every_seq_stored_once_across_a_historian_restart(backend, backends, run, tmp_path):
    store = _store(backends, backend)
    try:
        assert set(run["codes"]) == {0}
        log = run["logs"][backend].read_text()
        assert "caught up" in log  # the restart missed live records: the replay filled them
        for stream in ("telemetry", "events"):
            for loop in ("tank1", "tank2"):
                sent = sorted(r["seq"] for r in run["published"][stream] if r["loop"] == loop)
                stored = store.stored_seqs(stream, "lab", loop, 0)
                assert stored == list(range(len(stored))), f"{stream} {loop}: not contiguous"
                assert set(sent) <= set(stored), f"{stream} {loop}: published, not stored"
                if stream == "telemetry":
                    assert len(stored) >= PLANT_S * 0.95  # 1 s period, 10 min
        assert store.gaps() == []  # nothing was lost, so nothing is reported
        # a time range returns exactly what was published in it
        tele = [r for r in run["published"]["telemetry"] if r["loop"] == "tank2"]
        t_a, t_b = tele[100]["time"], tele[500]["time"]
        got = store.telemetry("lab", "tank2", t_a, t_b)
        assert [r["seq"] for r in got] == [r["seq"] for r in tele if t_a <= r["time"] < t_b]
        assert got[10] == next(r for r in tele if r["seq"] == got[10]["seq"])
        events = store.events("lab", None, 0, time.time() + 1)
        assert {e["loop"] for e in events} == {"tank1", "tank2"}
        assert store.loop_info("lab", "tank1")["limits"]["outputs"]["y1"]["unit"] == "V"
    finally:
        store.close()
    # the data file of a loop and time range (the commissioning format)
    out = tmp_path / "tank2.csv"
    from apc_gateway.cli import main

    where = backends[backend]
    code = main(
        ["export", "lab/tank2", *where, "--from", str(t_a), "--to", str(t_b), "--out", str(out)]
    )
    assert code == 0
    data = read_datafile(out)
    assert data.meta["site"] == "lab" and data.meta["loop"] == "tank2"
    assert [c.header() for c in data.columns][:4] == ["time [s]", "seq", "mode", "y.y1 [V]"]
    assert data.column("seq") == [float(r["seq"]) for r in got]
    assert data.column("y.y1") == pytest.approx([r["y"]["y1"] for r in got])
