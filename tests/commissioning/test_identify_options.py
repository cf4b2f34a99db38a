"""``apc-gateway identify`` options: --orders, --plot, --model-out, --from/--to, --json."""

from __future__ import annotations

import json
import shutil

import numpy as np
from test_identify_refusals import LOOP, _records, _write

from apc_gateway.cli import main
from plant_emulators.models.arx_file import load_arx_model


def test_orders_plot_and_model_file(tmp_path, capsys):
    loop = tmp_path / "loop.toml"
    shutil.copy(LOOP, loop)
    data = _write(tmp_path / "d.csv", _records(n=900))
    png, model = tmp_path / "fit.png", tmp_path / "model.toml"
    argv = ["identify", str(data), "--loop", str(loop), "--orders", "--json"]
    assert main([*argv, "--plot", str(png), "--model-out", str(model)]) == 0
    report = json.loads(capsys.readouterr().out)
    grid = {(g["n"], g["m"]): g["mean_fit"] for g in report["grid"]}
    assert len(grid) == 9  # n, m over 1..3
    # the data come from n = m = 2: first order fits worse, the choice is not below it
    assert grid[(1, 1)] < grid[(2, 2)] - 1.0
    assert report["n"] >= 2 and report["m"] >= 1
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    spec = load_arx_model(model)
    assert spec.A.shape[0] == report["n"] and spec.B.shape[0] == report["m"]
    # the model file's operating point is the fitted plant's rest for the first inputs
    np.testing.assert_allclose(spec.u0, [2.5, 2.5], atol=0.5)
    assert spec.noise_std > 0


def test_from_to_select_rows(tmp_path, capsys):
    loop = tmp_path / "loop.toml"
    shutil.copy(LOOP, loop)
    data = _write(tmp_path / "d.csv", _records(n=900))
    assert main(["identify", str(data), "--loop", str(loop), "--from", "100", "--to", "799"]) == 0
    assert "700 rows (700 s)" in capsys.readouterr().out
    assert main(["identify", str(data), "--loop", str(loop), "--from", "2000"]) == 2
    assert "no rows between --from and --to" in capsys.readouterr().err


def test_a_model_file_that_would_not_load_is_not_written(tmp_path, capsys):
    loop = tmp_path / "loop.toml"
    shutil.copy(LOOP, loop)
    recs = _records(n=600)
    for r in recs:  # the levels 8 V higher: the fitted rest is outside the 0..10 V range
        r["y"] = {k: v + 8.0 for k, v in r["y"].items()}
    model = tmp_path / "model.toml"
    argv = ["identify", str(_write(tmp_path / "d.csv", recs)), "--loop", str(loop)]
    assert main([*argv, "--model-out", str(model)]) == 2
    err = capsys.readouterr().err
    assert "outside the output's range [0, 10]: nothing written" in err
    assert not model.exists()
