"""``apc-gateway record`` and ``tail --json`` against a running gateway (real Modbus TCP,
real Zenoh on 127.0.0.1, free ports)."""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest
from conftest import Subscriber, emulator, free_port, gateway, loop_config, plant_time, until

from apc_gateway.cli import main
from apc_gateway.datafile import read_datafile

SPEED = 10.0
RUN_S = 60.0  # wall seconds of recording


async def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = await asyncio.to_thread(main, list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _close(a: float | None, b: object) -> bool:
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None
    return isinstance(b, int | float) and abs(a - float(b)) <= 1e-9 * max(1.0, abs(a))


async def test_record_reproduces_60_s_of_telemetry_with_no_seq_gap(capsys, tmp_path):
    zport = free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    async with emulator(speed=SPEED) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu, zenoh_port=zport)
        async with gateway(cfg, speed=SPEED, clock_source=lambda: plant_time(emu)) as gw:
            await until(lambda: len(gw.trace.t) > 3, 10, "cycles")
            sub = Subscriber(zport, "apc/lab/quadtank/telemetry")
            try:
                out = tmp_path / "rec-{site}-{loop}.csv"
                argv = ["record", "*/*", "--out", str(out), "--duration", str(RUN_S)]
                code, stdout, err = await _cli(capsys, *argv, "--connect", ep, "--json")
                assert code == 0, err
            finally:
                sub.close()
    stats = json.loads(stdout)
    (rec,) = stats["loops"].values()
    assert rec["missed"] == 0 and rec["restarts"] == 0
    df = read_datafile(tmp_path / "rec-lab-quadtank.csv")
    assert [c.header() for c in df.columns][:6] == [
        "time [s]",
        "seq",
        "mode",
        "y.y1 [V]",
        "y.y2 [V]",
        "ysp.y1 [V]",
    ]
    assert "u.v1 [V]" in [c.header() for c in df.columns]
    assert df.meta["period_s"] == "1" and df.meta["speed"] == "10"
    seq = np.array(df.column("seq"), dtype=int)
    assert seq.size >= 0.8 * RUN_S * SPEED / cfg.period_s  # ~10 records per wall second
    assert np.all(np.diff(seq) == 1)  # no gap in seq
    # the same records the independent subscriber saw, value for value
    published = {r["seq"]: r for r in sub.records}
    assert set(seq.tolist()) <= set(published)
    for k, s in enumerate(seq.tolist()):
        r = published[s]
        assert _close(df.column("time")[k], r["time"])
        assert df.column("mode")[k] == r["mode"]
        for name in ("y1", "y2"):
            assert _close(df.column(f"y.{name}")[k], r["y"].get(name))
            assert _close(df.column(f"ysp.{name}")[k], r["ysp"].get(name))
            assert df.column(f"quality.{name}")[k] == r["quality"][name]
        for name in ("v1", "v2"):
            assert _close(df.column(f"u.{name}")[k], r["u"].get(name))


async def test_tail_json_and_csv_and_record_errors(capsys, tmp_path):
    zport = free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    async with emulator(speed=SPEED) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu, zenoh_port=zport)
        async with gateway(cfg, speed=SPEED, clock_source=lambda: plant_time(emu)) as gw:
            await until(lambda: len(gw.trace.t) > 3, 10, "cycles")
            code, out, err = await _cli(capsys, "tail", "--connect", ep, "--count", "5", "--json")
            assert code == 0, err
            lines = [json.loads(line) for line in out.splitlines()]
            tele = [x for x in lines if x["stream"] == "telemetry"]
            assert tele and all(x["loop"] == "quadtank" and "seq" in x for x in tele)

            code, out, err = await _cli(
                capsys,
                "tail",
                "--csv",
                "--site",
                "lab",
                "--loop",
                "quadtank",
                "--connect",
                ep,
                "--count",
                "5",
            )
            assert code == 0, err
            head = out.splitlines()
            assert head[0] == "# apc-gateway data 1"
            assert "# period_s: 1" in head and "# speed: 10" in head
            assert any(h.startswith("time [s],seq,mode,y.y1 [V]") for h in head)
            assert len([h for h in head if not h.startswith("#")]) == 1 + 5

            try:
                import pyarrow.parquet as pq
            except ImportError:
                pq = None
            if pq is not None:  # the 'parquet' extra
                path = tmp_path / "rec.parquet"
                code, _, err = await _cli(
                    capsys,
                    "record",
                    "lab/quadtank",
                    "--out",
                    str(path),
                    "--connect",
                    ep,
                    "--count",
                    "8",
                )
                assert code == 0, err
                table = pq.read_table(path)
                assert table.num_rows == 8
                assert table.column_names[:4] == ["time [s]", "seq", "mode", "y.y1 [V]"]
                assert np.all(np.diff(table.column("seq").to_pylist()) == 1)
                meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
                assert meta["loop"] == "quadtank" and meta["period_s"] == "1"
                assert not (tmp_path / "rec.parquet.csv").exists()

    # bad arguments: one line, exit 2, nothing recorded
    code, _, err = await _cli(capsys, "record", "lab/*", "--out", str(tmp_path / "x.csv"))
    assert code == 2 and "put {site} and {loop} in the path" in err
    code, _, err = await _cli(capsys, "record", "lab/tank", "--out", "/nonexistent/x.csv")
    assert code == 2 and "is not a directory" in err
    code, _, err = await _cli(capsys, "tail", "--csv", "--connect", ep)
    assert code == 2 and "--csv needs --site and --loop" in err
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        code, _, err = await _cli(capsys, "record", "lab/t", "--out", str(tmp_path / "x.parquet"))
        assert code == 2 and "Parquet needs pyarrow" in err
