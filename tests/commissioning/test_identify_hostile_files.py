"""``apc-gateway identify`` on hostile data files and arguments: one line, exit 2.

Every test starts from a good data file of the tank loop (``test_identify_refusals``'s
known ARX plant) and spoils its text; the loop file must stay as it was (``--write``).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from test_identify_refusals import LOOP, _records, _write

from apc_gateway.cli import main


@pytest.fixture
def good(tmp_path: Path) -> tuple[Path, Path]:
    """A good data file and a copy of the loop file."""
    loop = tmp_path / "loop.toml"
    shutil.copy(LOOP, loop)
    return _write(tmp_path / "good.csv", _records(300)), loop


def _identify(capsys: pytest.CaptureFixture[str], data: Path, loop: Path, *extra: str) -> str:
    before = loop.read_bytes()
    code = main(["identify", str(data), "--loop", str(loop), "--write", *extra])
    _, err = capsys.readouterr()
    assert code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert loop.read_bytes() == before  # nothing written
    return err.strip()


def _spoil(good: Path, old: str, new: str, *, count: int = 1) -> Path:
    text = good.read_text(encoding="utf-8")
    assert old in text
    path = good.with_name("bad.csv")
    path.write_text(text.replace(old, new, count), encoding="utf-8")
    return path


def _row(good: Path, k: int) -> tuple[int, str]:
    """(line number, text) of data row ``k`` (from 1)."""
    lines = good.read_text(encoding="utf-8").splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("time")) + 1
    return first + k, lines[first + k - 1]


def test_a_bom_and_crlf_are_read(good, capsys):
    data, loop = good
    text = data.read_text(encoding="utf-8")
    bom = data.with_name("bom.csv")
    bom.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    code = main(["identify", str(bom), "--loop", str(loop)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "[controller.prior]" in out


def test_a_cell_over_the_csv_field_limit(good, capsys):
    data, loop = good
    _, row = _row(data, 3)
    bad = _spoil(data, row, row + "9" * 200_000)
    assert _identify(capsys, bad, loop) == (
        f"apc-gateway identify: {bad}: not CSV: field larger than field limit (131072)"
    )


@pytest.mark.parametrize("cell", ["nan", "inf", "-inf", "1e999", ""])
def test_a_time_that_is_not_finite(good, capsys, cell):
    data, loop = good
    line, row = _row(data, 10)
    time_text = row.split(",", 1)[0]
    bad = _spoil(data, row, cell + row[len(time_text) :])
    assert _identify(capsys, bad, loop) == (
        f"apc-gateway identify: {bad}:{line}: time: {cell!r} is not a finite number"
    )


def test_time_that_goes_back_or_stands_still(good, capsys):
    data, loop = good
    _, row9 = _row(data, 9)
    _, row10 = _row(data, 10)
    t9 = row9.split(",", 1)[0]
    bad = _spoil(data, row10, t9 + row10[len(row10.split(",", 1)[0]) :])
    assert _identify(capsys, bad, loop) == (
        f"apc-gateway identify: {bad}: time does not increase: {float(t9)!r} s in row 9, "
        f"{float(t9)!r} s in row 10 (1 such rows)"
    )


def test_a_column_twice(good, capsys):
    data, loop = good
    line, _ = _row(data, 0)
    bad = _spoil(data, "y.y2 [V],", "y.y1 [V],")
    assert _identify(capsys, bad, loop) == (
        f"apc-gateway identify: {bad}:{line}: column 'y.y1' appears twice"
    )


def test_units_other_than_the_loops(good, capsys):
    data, loop = good
    line, _ = _row(data, 0)
    bad = _spoil(data, "y.y1 [V]", "y.y1 [mV]")
    assert _identify(capsys, bad, loop) == (
        f"apc-gateway identify: {bad}: column y.y1 is in 'mV', the loop's y1 in 'V': record in "
        "the loop's units"
    )
    bad = _spoil(data, "time [s]", "time [ms]")
    assert _identify(capsys, bad, loop) == (
        f"apc-gateway identify: {bad}:{line}: time is in 'ms': the data format has 'time [s]'"
    )


def test_a_plot_matplotlib_cannot_write(good, capsys, tmp_path):
    pytest.importorskip("matplotlib")
    data, loop = good
    err = _identify(capsys, data, loop, "--plot", str(tmp_path / "fit.xyz"))
    assert err.startswith(f"apc-gateway identify: --plot {tmp_path / 'fit.xyz'}: Format 'xyz'")
    assert err.endswith(": nothing written")
    assert not (tmp_path / "fit.xyz").exists()


@pytest.mark.parametrize("option", ["--from", "--to"])
@pytest.mark.parametrize("value", ["nan", "inf", "1e999"])
def test_from_and_to_must_be_finite(good, capsys, option, value):
    data, loop = good
    assert _identify(capsys, data, loop, f"{option}={value}") == (
        f"apc-gateway identify: argument {option}: must be a finite number, got {value}"
    )


_PRIOR = LOOP.read_text(encoding="utf-8").split("[controller.prior]\n", 1)[1].split("\n\n", 1)[0]


def test_write_into_an_inline_prior_table(good, capsys):
    """``prior = { A = ..., B = ... }`` in [controller]: written on one line, loadable."""
    data, loop = good
    text = loop.read_text(encoding="utf-8")
    a_line, b_line = _PRIOR.splitlines()
    text = text.replace(f"[controller.prior]\n{_PRIOR}\n", "")
    text = text.replace("[controller]\n", f"[controller]\nprior = {{ {a_line}, {b_line} }}\n", 1)
    loop.write_text(text, encoding="utf-8")
    code = main(["identify", str(data), "--loop", str(loop), "--write"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert f"{loop}: [controller.prior] written (n = 2, m = 2)" in out
    assert main(["check", str(loop)]) == 0, capsys.readouterr().err
    assert capsys.readouterr().out.startswith(f"{loop}: ok ")


def test_a_loop_file_with_a_bom(good, capsys):
    data, loop = good
    loop.write_bytes(b"\xef\xbb\xbf" + loop.read_bytes())
    assert main(["check", str(loop)]) == 0, capsys.readouterr().err
    capsys.readouterr()
    assert main(["identify", str(data), "--loop", str(loop), "--write"]) == 0
    capsys.readouterr()
    assert not loop.read_bytes().startswith(b"\xef\xbb\xbf")
    assert main(["check", str(loop)]) == 0


def test_a_data_file_over_the_size_limit(good, capsys, monkeypatch):
    import apc_gateway.datafile as datafile

    data, loop = good
    monkeypatch.setattr(datafile, "MAX_FILE_BYTES", 1 << 20)
    with data.open("a", encoding="utf-8") as fh:
        fh.write("#" * (1 << 20) + "\n")
    assert _identify(capsys, data, loop) == (
        f"apc-gateway identify: {data}: larger than 1 MiB: split the recording"
    )
