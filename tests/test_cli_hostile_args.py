"""Hostile command-line arguments: one line naming the argument, exit 2, no traceback.

Nothing here connects anywhere: every argument is refused before a session opens.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from apc_gateway.cli import main


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    assert out == "" and err.endswith("\n") and err.count("\n") == 1, err
    return err.rstrip("\n")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["router", "--listen", "tcp/127.0.0.1:99999"],
            "apc-gateway router: invalid zenoh listen endpoint 'tcp/127.0.0.1:99999': tcp needs "
            "HOST:PORT with a port in 0..65535, e.g. 'tcp/127.0.0.1:7447'",
        ),
        (
            ["router", "--listen", "tcp/127.0.0.1:0", "--connect", "udp/"],
            "apc-gateway router: invalid zenoh connect endpoint 'udp/': expected "
            "<protocol>/<address>, e.g. 'tcp/127.0.0.1:7447'",
        ),
        (
            ["router", "--listen", "tcp/host"],
            "apc-gateway router: invalid zenoh listen endpoint 'tcp/host': tcp needs HOST:PORT "
            "with a port in 0..65535, e.g. 'tcp/127.0.0.1:7447'",
        ),
        (
            ["tail", "--connect", "tcp/127.0.0.1:x"],
            "apc-gateway tail: --connect: invalid zenoh connect endpoint 'tcp/127.0.0.1:x': tcp "
            "needs HOST:PORT with a port in 0..65535, e.g. 'tcp/127.0.0.1:7447'",
        ),
        (
            ["health", "--file", "/tmp/x", "--max-age", "1e999"],
            "apc-gateway health: argument --max-age: must be a finite number > 0, got 1e999",
        ),
        (
            ["run", "--speed", "inf", "x.toml"],
            "apc-gateway run: argument --speed: must be a finite number > 0, got inf",
        ),
    ],
)
def test_bad_endpoints_and_numbers(capsys, argv, message):
    assert _run(capsys, *argv) == message


def test_router_config_file_mistakes_exit_2(capsys, tmp_path: Path):
    listen = ["router", "--listen", "tcp/127.0.0.1:0", "--config"]
    missing = tmp_path / "none.json5"
    assert _run(capsys, *listen, str(missing)) == (
        f"apc-gateway router: --config: zenoh config file {str(missing)!r} not found"
    )
    assert _run(capsys, *listen, str(tmp_path)) == (
        f"apc-gateway router: --config: zenoh config file {str(tmp_path)!r} not found"
    )
    broken = tmp_path / "broken.json5"
    broken.write_text("{ listen: { endpoints: [\n", encoding="utf-8")
    err = _run(capsys, *listen, str(broken))  # one line, though json5's message has several
    assert err.startswith(
        f"apc-gateway router: --config: invalid zenoh config file {str(broken)!r}: "
    )
    binary = tmp_path / "binary.json5"
    binary.write_bytes(b"\xff\xfe\x00")
    err = _run(capsys, *listen, str(binary))
    assert err.startswith(
        f"apc-gateway router: --config: invalid zenoh config file {str(binary)!r}: "
    )


def test_record_out_that_is_a_directory(capsys, tmp_path: Path):
    assert _run(capsys, "record", "lab/t", "--out", str(tmp_path)) == (
        f"apc-gateway record: --out {str(tmp_path)!r}: {tmp_path} is a directory, not a file"
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["bench", "fleet", "--loss-pct", "150"],
            "apc-gateway bench fleet: argument --loss-pct: must be a number in 0..100 %, got 150",
        ),
        (
            ["bench", "fleet", "--loss-pct", "nan"],
            "apc-gateway bench fleet: argument --loss-pct: must be a number in 0..100 %, got nan",
        ),
        (
            ["bench", "fleet", "--delay-ms", "-5"],
            "apc-gateway bench fleet: argument --delay-ms: must be a number in 0..10000 ms, got -5",
        ),
        (
            ["bench", "fleet", "--gateways", "91"],
            "apc-gateway bench fleet: argument --gateways: must be in 1..90, got 91",
        ),
        (
            ["bench", "gateway", "--baseline", "/nonexistent-checkout"],
            "apc-gateway bench gateway: --baseline /nonexistent-checkout: not a checkout (no "
            "apc_gateway directory in it)",
        ),
    ],
)
def test_bench_arguments(capsys, argv, message):
    assert _run(capsys, *argv) == message  # nothing started: no namespace, no process


@pytest.mark.parametrize("value", ["nan", "inf", "1e999"])
def test_export_times_must_be_finite(capsys, tmp_path: Path, value):
    db = tmp_path / "h.sqlite"
    db.touch()
    out = tmp_path / "e.csv"
    argv = ["export", "lab/t", "--db", str(db), "--from", value, "--out", str(out)]
    assert _run(capsys, *argv) == (
        f"apc-gateway export: {value!r} is not a time (a finite number of unix seconds)"
    )
    assert not out.exists()


def test_write_datafile_onto_a_directory_leaves_no_tmp(tmp_path: Path):
    from apc_gateway.datafile import Column, DataFile, write_datafile

    target = tmp_path / "out"
    target.mkdir()
    with pytest.raises(OSError):
        write_datafile(target, DataFile([Column("time", "s")], [[1.0]]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
