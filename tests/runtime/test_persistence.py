from __future__ import annotations

import json
import os

import numpy as np
import pytest

from apc_gateway.runtime import StateFileError, load_state, save_state


def test_round_trip_with_arrays(tmp_path):
    path = tmp_path / "loop.json"
    state = {"theta": np.arange(6.0).reshape(3, 2), "n": 3, "nested": {"P": np.eye(2)}}
    save_state(path, "tank", state)
    back = load_state(path, "tank")
    np.testing.assert_array_equal(back["theta"], state["theta"])
    np.testing.assert_array_equal(back["nested"]["P"], np.eye(2))
    assert back["n"] == 3
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    assert [p.name for p in tmp_path.iterdir()] == ["loop.json"]  # no temp file left


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda t: t[: len(t) // 2], "truncated or corrupt"),
        (lambda t: t.replace('"sha256": "', '"sha256": "0'), "checksum mismatch"),
        (lambda t: json.dumps({"format": "other"}), "not an apc-gateway/state/1 file"),
        (lambda t: t.replace('"loop": "tank"', '"loop": "drone"'), "state of loop 'drone'"),
    ],
)
def test_damaged_files_are_refused_with_a_reason(tmp_path, damage, message):
    path = tmp_path / "loop.json"
    save_state(path, "tank", {"x": np.ones(3)})
    path.write_text(damage(path.read_text()))
    with pytest.raises(StateFileError, match=message):
        load_state(path, "tank")


def test_missing_file_is_a_plain_cold_start(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_state(tmp_path / "none.json", "tank")


def test_a_failed_write_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "loop.json"
    save_state(path, "tank", {"v": 1})

    def boom(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="disk full"):
        save_state(path, "tank", {"v": 2})
    monkeypatch.undo()
    assert load_state(path, "tank") == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["loop.json"]
