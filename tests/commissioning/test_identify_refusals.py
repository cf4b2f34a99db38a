"""``apc-gateway identify`` refuses data that cannot identify the model, saying why.

Data files are made from a known 2x2 ARX plant driven by a PRBS (the tank loop file's
signals); each test spoils one thing. Nothing is ever written to the loop file then.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from apc_gateway.cli import main
from apc_gateway.datafile import DataFile, read_datafile, telemetry_columns, write_datafile
from plant_emulators.models.arx_plant import ArxPlant

ROOT = Path(__file__).resolve().parents[2]
LOOP = ROOT / "configs" / "quadtank-modbus.toml"
A = np.array([[[1.5, 0.05], [0.02, 1.4]], [[-0.56, -0.03], [-0.01, -0.48]]])
B = np.array([[[0.1, 0.02], [0.03, 0.12]], [[0.05, 0.01], [0.02, 0.04]]])


def _records(n: int = 600, seed: int = 4) -> list[dict]:
    rng = np.random.default_rng(seed)
    rest = np.array([5.0, 4.0])  # V: the outputs at rest for inputs 2.5 V, in their range
    c = (np.eye(2) - A.sum(axis=0)) @ rest - B.sum(axis=0) @ np.full(2, 2.5)
    plant = ArxPlant(A, B, 1.0, c=c, noise_std=0.002, seed=seed)
    plant.rest([2.5, 2.5])
    u = np.full(2, 2.5)
    recs = []
    for k in range(n):
        if k % 5 == 0:
            u = 2.5 + rng.choice([-0.4, 0.4], size=2)
        y = plant.outputs()  # a row: y read, then u written (it acts from the next row)
        plant.step(u, 1.0)
        recs.append(
            {
                "time": 1.7e9 + k,
                "seq": k,
                "mode": "TEST",
                "y": {"y1": y[0], "y2": y[1]},
                "ysp": {"y1": 5.0, "y2": 4.0},
                "u": {"v1": u[0], "v2": u[1]},
                "quality": {"y1": "GOOD", "y2": "GOOD"},
            }
        )
    return recs


def _write(path: Path, recs: list[dict]) -> Path:
    from apc_gateway.datafile import telemetry_row

    outs, ins = ["y1", "y2"], ["v1", "v2"]
    cols = telemetry_columns(outs, ins, {"y1": "V", "y2": "V", "v1": "V", "v2": "V"})
    rows = [telemetry_row(r, outs, ins) for r in recs]
    write_datafile(path, DataFile(cols, rows, {"site": "lab", "loop": "quadtank", "period_s": "1"}))
    return path


@pytest.fixture
def loop(tmp_path: Path) -> Path:
    p = tmp_path / "loop.toml"
    shutil.copy(LOOP, p)
    return p


def _identify(capsys, data: Path, loop: Path) -> tuple[int, str, str]:
    before = loop.read_bytes()
    code = main(["identify", str(data), "--loop", str(loop), "--write"])
    out = capsys.readouterr()
    if code != 0:
        assert loop.read_bytes() == before  # nothing written on a refusal
    assert "Traceback" not in out.err
    return code, out.out, out.err


def test_good_data_is_identified_and_written(tmp_path, loop, capsys):
    code, out, _ = _identify(capsys, _write(tmp_path / "d.csv", _records()), loop)
    assert code == 0, out
    assert "[controller.prior] written" in out
    text = loop.read_text()
    assert "identified by apc-gateway identify from d.csv" in text
    assert "validation fit y1 99." in text


def test_a_constant_input_is_refused_naming_it(tmp_path, loop, capsys):
    recs = _records()
    for r in recs:
        r["u"]["v2"] = 2.5
    code, _, err = _identify(capsys, _write(tmp_path / "d.csv", recs), loop)
    assert code == 2
    assert "no excitation on input v2: it is constant over rows 1..600" in err


def test_gaps_are_refused_with_the_rows(tmp_path, loop, capsys):
    recs = _records()
    del recs[300:303]  # three periods lost: seq and time jump
    code, _, err = _identify(capsys, _write(tmp_path / "d.csv", recs), loop)
    assert code == 2
    assert "gap: seq jumps from 299 to 303 between rows 300 and 301" in err

    recs = _records()
    for r in recs[400:]:
        r["time"] += 5.0  # no seq column problem, but the clock jumps
    df = read_datafile(_write(tmp_path / "d2.csv", recs))
    del df  # the file is valid CSV; identify must see the time gap
    code, _, err = _identify(capsys, tmp_path / "d2.csv", loop)
    assert code == 2
    assert "gap: 6 s between rows 400 and 401 (period 1 s" in err


def test_too_short_data_is_refused_with_the_rows_needed(tmp_path, loop, capsys):
    code, _, err = _identify(capsys, _write(tmp_path / "d.csv", _records(n=40)), loop)
    assert code == 2
    assert "too short: 40 rows, need at least" in err
    assert "n = 2, m = 2 for 2 outputs and 2 inputs" in err


def test_bad_quality_is_refused(tmp_path, loop, capsys):
    recs = _records()
    recs[123]["quality"]["y1"] = "BAD"
    code, _, err = _identify(capsys, _write(tmp_path / "d.csv", recs), loop)
    assert code == 2
    assert "bad quality: y1 is BAD in row 124" in err


def test_data_that_overflows_is_refused(tmp_path, loop, capsys):
    recs = _records()
    for k, r in enumerate(recs):  # finite numbers whose squares overflow
        r["y"]["y1"] = 1e300 * (1 + 1e-3 * (k % 7))
    code, _, err = _identify(capsys, _write(tmp_path / "d.csv", recs), loop)
    assert code == 2
    assert "explodes" in err or "non-finite" in err


def test_a_non_finite_fit_is_never_written(tmp_path, loop, capsys, monkeypatch):
    import apc_gateway.commissioning.identify as ident

    real = ident.fit_model

    def poisoned(*args, **kw):
        A, B, c, method = real(*args, **kw)
        B = B.copy()
        B[0, 0, 1] = np.nan
        return A, B, c, method

    monkeypatch.setattr(ident, "fit_model", poisoned)
    code, _, err = _identify(capsys, _write(tmp_path / "d.csv", _records()), loop)
    assert code == 2
    assert "non-finite coefficients" in err and "nothing written" in err


def test_the_loop_file_writer_refuses_non_finite_coefficients():
    from apc_gateway.commissioning.loopfile import LoopFileError, updated_loop_text

    A = np.zeros((2, 2, 2))
    B = np.ones((2, 2, 2))
    B[1, 0, 0] = np.inf
    with pytest.raises(LoopFileError, match="non-finite"):
        updated_loop_text(LOOP.read_text(), A, B)


def test_missed_cycles_are_refused_unless_filled_and_seq_gaps_never(tmp_path, loop, capsys):
    recs = _records()
    del recs[250]  # a missed cycle: the clock jumps by two periods, seq goes on by one
    for k, r in enumerate(recs):
        r["seq"] = k
    data = _write(tmp_path / "d.csv", recs)
    code, _, err = _identify(capsys, data, loop)
    assert code == 2
    assert "gap: 2 s between rows 250 and 251" in err
    assert "they are missed cycles: --fill-gaps 1 fills them" in err

    code = main(["identify", str(data), "--loop", str(loop), "--fill-gaps", "1"])
    out = capsys.readouterr().out
    assert code == 0
    assert "filled 1 missed cycles after rows 250: inputs held, outputs interpolated" in out

    recs = _records()
    del recs[250]  # lost on the way: seq jumps too; what was written then is unknown
    code = main(
        ["identify", str(_write(tmp_path / "e.csv", recs)), "--loop", str(loop), "--fill-gaps", "3"]
    )
    assert code == 2
    assert "gap: seq jumps from 249 to 251" in capsys.readouterr().err
