"""Command-line polish found by a new user (issue 13): schema help, messages, scenarios,
progress, "did you mean", the state directory outside a checkout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from apc_gateway.app import LoopSpec, default_state_dir, source_tree_of, state_path_for
from apc_gateway.cli import main
from apc_gateway.config import load_loop_config
from apc_gateway.offline.quality import SCENARIOS as BENCH_SCENARIOS
from apc_gateway.offline.scenario import SCENARIO_DIR
from apc_gateway.scenarios import CATALOG, help_epilog, names_for

ROOT = Path(__file__).resolve().parents[1]
TANK = ROOT / "configs" / "quadtank-modbus.toml"


def _properties(schema: dict) -> list[tuple[str, dict]]:
    out = [(f"LoopConfig.{k}", v) for k, v in schema["properties"].items()]
    for name, d in schema.get("$defs", {}).items():
        out += [(f"{name}.{k}", v) for k, v in d.get("properties", {}).items()]
    return out


def test_every_schema_property_has_a_description(capsys):
    assert main(["schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    props = _properties(schema)
    assert len(props) > 100
    missing = [name for name, p in props if not str(p.get("description", "")).strip()]
    assert missing == []


def test_certs_names_the_force_flag(tmp_path, capsys):
    args = ["certs", "--cert", str(tmp_path / "c.der"), "--key", str(tmp_path / "k.pem")]
    args += ["--uri", "urn:test:client"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "exists (add --force to replace it)" in err and "overwrite" not in err
    assert main([*args, "--force"]) == 0


def test_one_scenario_list_matches_both_commands():
    assert sorted(names_for("simulate")) == sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
    assert names_for("bench quality") == list(BENCH_SCENARIOS)
    assert all(s.run_s > 0 and s.summary for s in CATALOG)


@pytest.mark.parametrize("argv", [["simulate", "--help"], ["bench", "quality", "--help"]])
def test_both_helps_show_the_list_with_run_times(argv, capsys):
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert help_epilog() in out
    for s in CATALOG:
        assert s.name in out
    assert "tank-min-phase" in out and "min-phase-paper" in out and "~" in out


def test_a_scenario_of_the_other_command_or_a_typo_is_explained(capsys):
    assert main(["simulate", str(TANK), "--scenario", "min-phase-paper"]) == 2
    err = capsys.readouterr().err
    assert "is a scenario of 'apc-gateway bench quality'" in err and "tank-min-phase" in err
    assert main(["simulate", str(TANK), "--scenario", "tank-min-phse"]) == 2
    assert "did you mean 'tank-min-phase'?" in capsys.readouterr().err
    assert main(["bench", "quality", "--scenario", "tank-min-phase"]) == 2
    assert "is a scenario of 'apc-gateway simulate'" in capsys.readouterr().err
    assert main(["bench", "quality", "--scenario", "nmp-papr"]) == 2
    assert "did you mean 'nmp-paper'" in capsys.readouterr().err


def test_bench_quality_reports_progress_on_stderr(capsys):
    assert main(["bench", "quality", "--scenario", "min-phase-paper", "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["rows"]  # stdout stays one JSON object
    assert "scenario 1/1 min-phase-paper ..." in captured.err
    assert "scenario 1/1 min-phase-paper done in" in captured.err


def test_an_unknown_key_gets_did_you_mean(tmp_path, capsys):
    text = TANK.read_text().replace("\nhost = ", "\nhots = ", 1)
    text = text.replace("\nforgetting = ", "\nforgeting = ", 1)
    text = text.replace('name = "v1"\nunit = "V"', 'name = "v1"\nunits = "V"', 1)
    cfg = tmp_path / "typo.toml"
    cfg.write_text(text)
    assert main(["check", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "plant.hots: unknown key (check the spelling); did you mean 'host'?" in err
    assert "controller.adaptation.forgeting: unknown key" in err
    assert "did you mean 'forgetting'?" in err
    assert "inputs[0].units: unknown key (check the spelling); did you mean 'unit'?" in err
    assert "Traceback" not in err


def test_state_of_a_loop_file_in_a_checkout_goes_outside_it(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    assert default_state_dir() == tmp_path / "xdg" / "apc-gateway"
    spec = LoopSpec(load_loop_config(TANK), TANK)
    assert source_tree_of(TANK) == ROOT
    assert state_path_for(spec, None) == tmp_path / "xdg" / "apc-gateway" / "quadtank.json"
    # an explicit --state-dir still wins
    assert state_path_for(spec, tmp_path / "s") == tmp_path / "s" / "quadtank.json"
    # outside a checkout the relative path stays next to the loop file
    outside = tmp_path / "etc" / "tank.toml"
    outside.parent.mkdir()
    shutil.copy(TANK, outside)
    if source_tree_of(outside) is None:
        spec = LoopSpec(load_loop_config(outside), outside)
        assert state_path_for(spec, None) == outside.parent / "state" / "quadtank.json"
