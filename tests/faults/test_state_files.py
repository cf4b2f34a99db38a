"""Hostile state files that are valid JSON (defect 7): ignored with one warning, cold start.

Every file here is forged with a correct checksum, so only the content can refuse it. Three
levels are tested: :func:`load_state` (one :class:`StateFileError`), the controller's
``restore`` (one :class:`StateError`, nothing half-restored), and a whole control loop
(exactly one warning and one ``state_ignored`` event, a cold start, and saving works
afterwards). Then :func:`save_state` failures and the removal of stale temp files.
"""

from __future__ import annotations

import asyncio
import copy
import hashlib
import json
import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from apc_gateway.config import load_loop_config
from apc_gateway.control import StateError
from apc_gateway.fieldbus.base import Quality, Reading, SignalValue
from apc_gateway.runtime import (
    ControlLoop,
    ManualClock,
    SignalPlan,
    StateFileError,
    load_state,
    persistence,
    remove_stale_temp_files,
    save_state,
)
from apc_gateway.runtime.controller_factory import build_controller
from apc_gateway.runtime.persistence import FORMAT, _to_jsonable

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "quadtank-modbus.toml"
CFG = load_loop_config(CONFIG)
LOOP = CFG.name


# ------------------------------------------------------------------ forging files
def forge(path: Path, payload: str, loop: str = LOOP) -> None:
    """A state file around ``payload`` (any text) with a correct checksum."""
    digest = hashlib.sha256(payload.encode("utf-8", "surrogatepass")).hexdigest()
    doc = {"format": FORMAT, "loop": loop, "sha256": digest, "payload": payload}
    path.write_text(json.dumps(doc))


def _good_doc() -> dict[str, Any]:
    """The jsonable state document of a controller that ran a few samples."""
    ctrl = build_controller(CFG, np.array([5.48, 3.67]), np.array([2.5, 2.5]))
    for k in range(30):
        u = np.array([2.5 + 0.1 * np.sin(k), 2.5 + 0.1 * np.cos(k)])
        ctrl.track(np.array([5.48 + 0.01 * np.sin(k / 3), 3.67 + 0.01 * np.cos(k / 2)]), u)
    return _to_jsonable({"controller": dict(ctrl.state()), "mode": "MONITOR", "saved_at": 1.0})


GOOD = _good_doc()
MARKERS = {'"@INF@"': "Infinity", '"@NAN@"': "NaN", '"@BIG@"': "1e400", '"@HUGEINT@"': "9" * 5000}


def _estimator(doc: dict) -> dict:
    return doc["controller"]["estimator"]


def _set(path: tuple, value: Any) -> Callable[[dict], None]:
    def mutate(doc: dict) -> None:
        target = doc
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return mutate


def _array(value: Any, dtype: str = "float64") -> dict:
    return {"__ndarray__": value, "dtype": dtype}


def _P(transform: Callable[[np.ndarray], np.ndarray]) -> Callable[[dict], None]:
    def mutate(doc: dict) -> None:
        P = np.array(_estimator(doc)["P"]["__ndarray__"])
        _estimator(doc)["P"] = _array(transform(P).tolist())

    return mutate


def _asym(P: np.ndarray) -> np.ndarray:
    P = P.copy()
    P[0, 1] += 0.5
    return P


D = 8  # parameters of the tank's increments model: r n + s m
# id -> (mutation of the jsonable document, message of load_state or restore)
PAYLOADS: dict[str, tuple[Callable[[dict], None], str]] = {
    "sample-Infinity": (_set(("controller", "sample"), "@INF@"), "holds Infinity"),
    "sample-1e400": (_set(("controller", "sample"), "@BIG@"), "holds the number 1e400"),
    "sample-5000-digits": (_set(("controller", "sample"), "@HUGEINT@"), "cannot be read"),
    "sample-negative": (_set(("controller", "sample"), -3), "state.sample: -3 is outside"),
    "sample-float": (
        _set(("controller", "sample"), 2.5),
        "state.sample: must be a whole number, got 2.5",
    ),
    "sample-string": (_set(("controller", "sample"), "12"), "state.sample: must be a whole number"),
    "offset-NaN": (
        _set(("controller", "bumpless", "offset"), _array(["@NAN@", 0.0])),
        "holds NaN",
    ),
    "offset-shape": (
        _set(("controller", "bumpless", "offset"), _array([1.0, 2.0, 3.0])),
        "state.bumpless.offset: has shape (3,), need (2,)",
    ),
    "offset-string": (
        _set(("controller", "bumpless", "offset"), "abc"),
        "state.bumpless.offset: must be an array of shape (2,)",
    ),
    "bumpless-left-above-total": (
        _set(("controller", "bumpless"), {"total": 2, "left": 7, "offset": None}),
        "state.bumpless.left: 7 is outside [0, 2]",
    ),
    "theta-1e300": (
        _set(("controller", "estimator", "theta"), _array([[1e300, 0.0]] * D)),
        "state.estimator.theta: holds values beyond 1e+16",
    ),
    "theta-1e14": (
        _set(("controller", "estimator", "theta"), _array([[1e14, 0.0]] * D)),
        "state.estimator.theta: holds values beyond 1e+12",
    ),
    "theta-explosive": (
        _set(("controller", "estimator", "theta"), _array([[1e11, 1e11]] * D)),
        "state.estimator.theta: the stored model's predictions over the horizon reach",
    ),
    "theta-ragged": (
        _set(("controller", "estimator", "theta"), _array([[1.0, 0.0]] * 7 + [[1.0]])),
        "not an array of numbers",
    ),
    "theta-strings": (
        _set(("controller", "estimator", "theta"), _array([["a", "b"]] * D)),
        "not an array of numbers",
    ),
    "theta-dtype-object": (
        _set(("controller", "estimator", "theta"), _array([[1.0, 0.0]] * D, "object")),
        "array of dtype 'object'",
    ),
    "theta-shape": (
        _set(("controller", "estimator", "theta"), _array([[1.0, 0.0]] * 3)),
        "state.estimator.theta: has shape (3, 2), need (8, 2)",
    ),
    "P-not-symmetric": (_P(_asym), "state.estimator.P: not symmetric positive definite"),
    "P-negative-definite": (_P(lambda P: -P), "state.estimator.P: not symmetric positive definite"),
    "P-beyond-trace-max": (_P(lambda P: 1e6 * np.eye(D)), "state.estimator.P: holds values beyond"),
    "P-huge": (_P(lambda P: 1e300 * np.eye(D)), "holds values beyond 1e+16"),
    "resets-negative": (
        _set(("controller", "estimator", "resets"), -1),
        "state.estimator.resets: -1 is outside",
    ),
    "updates-bool": (
        _set(("controller", "estimator", "updates"), True),
        "state.estimator.updates: must be a whole number, got True",
    ),
    "trace-bounded-number": (
        _set(("controller", "estimator", "trace_bounded"), 1),
        "state.estimator.trace_bounded: must be true or false, got 1",
    ),
    "x-shape": (
        _set(("controller", "x"), _array([1.0, 2.0])),
        "state.x: has shape (2,), need (12,)",
    ),
    "x-huge": (
        _set(("controller", "x"), _array([1.0] * 1_000_000)),
        "state.x: has shape (1000000,), need (12,)",
    ),
    "x-1e300": (_set(("controller", "x"), _array([1e300] * 12)), "holds values beyond"),
    "structure-other": (
        _set(("controller", "structure", "horizon"), 5),
        "stored controller structure",
    ),
    "structure-list": (_set(("controller", "structure"), [1, 2]), "stored controller structure"),
    "no-estimator": (
        lambda doc: doc["controller"].pop("estimator"),
        "state: has no 'estimator'",
    ),
    "controller-list": (_set(("controller",), [1, 2, 3]), "state: must be a mapping, got list"),
    "no-controller": (lambda doc: doc.pop("controller"), "state: must be a mapping, got NoneType"),
    "unknown-field-huge-number": (
        _set(("controller", "future_field"), 1e20),
        "state.future_field: 1e+20 is not a finite number of bounded size",
    ),
    "unknown-field-long-text": (
        _set(("controller", "future_field"), "x" * 5000),
        "state.future_field: a string of 5000 characters",
    ),
}

RAW: dict[str, tuple[str, str]] = {  # payload text -> message of load_state
    "deep-100000": ('{"controller": ' + "[" * 100_000 + "]" * 100_000 + "}", "nested more"),
    "payload-list": ("[1, 2, 3]", "the payload is not a mapping"),
    "payload-number": ("1", "the payload is not a mapping"),
    "surrogate": ('{"controller": "\\ud800"}', "state: must be a mapping, got str"),
}


def _payload(mutation: Callable[[dict], None]) -> str:
    doc = copy.deepcopy(GOOD)
    mutation(doc)
    text = json.dumps(doc, separators=(",", ":"))
    for marker, literal in MARKERS.items():
        text = text.replace(marker, literal)
    return text


def _write_hostile(path: Path, case: str) -> str:
    """Write one hostile file (or directory, FIFO); return the expected message part."""
    if case in PAYLOADS:
        mutation, message = PAYLOADS[case]
        forge(path, _payload(mutation))
        return message
    if case in RAW:
        text, message = RAW[case]
        forge(path, text)
        return message
    if case == "directory":
        path.mkdir()
        (path / "x").write_text("{}")
        return "is a directory, not a state file"
    if case == "fifo":
        os.mkfifo(path)
        return "not a regular file"
    if case == "not-utf8":
        path.write_bytes(b'{"format": "\xff\xfe"}')
        return "not a text file"
    if case == "other-loop-huge-name":
        forge(path, _payload(lambda d: None), loop="x" * 10_000)
        return "state of loop 'xxxxxxxx"
    if case == "empty":
        path.write_text("")
        return "truncated or corrupt"
    raise AssertionError(case)


ALL = [*PAYLOADS, *RAW, "directory", "fifo", "not-utf8", "other-loop-huge-name", "empty"]


# ------------------------------------------------------------------ load_state
def test_the_good_document_warm_starts_a_controller(tmp_path):
    path = tmp_path / "quadtank.json"
    forge(path, _payload(lambda d: None))
    ctrl = build_controller(CFG, np.array([5.0, 3.0]), np.array([2.0, 2.0]))
    ctrl.restore(load_state(path, LOOP)["controller"])
    assert ctrl.diagnostics.sample == 30


@pytest.mark.parametrize("case", ALL)
def test_load_and_restore_raise_one_documented_error(tmp_path, case):
    path = tmp_path / "quadtank.json"
    message = _write_hostile(path, case)
    ctrl = build_controller(CFG, np.array([5.0, 3.0]), np.array([2.0, 2.0]))
    before = json.dumps(_to_jsonable(ctrl.state()))
    with pytest.raises((StateFileError, StateError)) as info:
        doc = load_state(path, LOOP)
        ctrl.restore(doc.get("controller"))
    assert message in str(info.value)
    assert len(str(info.value)) < 400  # values are cut
    assert json.dumps(_to_jsonable(ctrl.state())) == before  # nothing half-restored


def test_a_file_beyond_the_size_limit_is_refused_unread(tmp_path, monkeypatch):
    path = tmp_path / "quadtank.json"
    forge(path, _payload(lambda d: None))
    monkeypatch.setattr(persistence, "MAX_STATE_BYTES", 1000)
    with pytest.raises(StateFileError, match=r"bytes, more than a state can be"):
        load_state(path, LOOP)


# ------------------------------------------------------------------ a control loop
class Sink:
    dropped = 0

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []

    def register_loop(self, *args: Any, **kw: Any) -> None:
        pass

    def unregister_loop(self, loop: str) -> None:
        pass

    def publish_telemetry(self, loop: str, record: Mapping[str, Any]) -> None:
        pass

    def publish_event(self, loop: str, event: Mapping[str, Any]) -> None:
        self.events.append(dict(event))

    def close(self) -> None:
        pass


class Plc:
    """The tank's registers; the outputs move a little so they never look frozen."""

    def __init__(self) -> None:
        self.plan = SignalPlan.from_config(CFG)
        self.values = {"y1": 5.48, "y2": 3.67, "y1:sp": 5.48, "y2:sp": 3.67, ":mode": 0.0}
        self.values |= {"v1": 2.5, "v2": 2.5, "v1:applied": 2.5, "v2:applied": 2.5}
        self.t = 0.0
        self.connected = True

    async def connect(self) -> None:
        self.connected = True

    async def read(self) -> Reading:
        self.t += 1.0
        wiggle = 1e-3 * np.sin(self.t)
        values = {
            n: SignalValue(
                self.values.get(n, 0.0) + (wiggle if n in self.plan.outputs else 0.0),
                Quality.GOOD,
            )
            for n in self.plan.reads
        }
        return Reading(values, self.t, self.t)

    async def write(self, commands: Mapping[str, float]) -> None:
        self.values.update(commands)

    async def close(self) -> None:
        self.connected = False


def _loop(path: Path) -> tuple[ControlLoop, Sink]:
    sink = Sink()
    return ControlLoop(CFG, Plc(), sink, clock=ManualClock(), state_path=path), sink


async def test_a_valid_file_warm_starts_the_loop(tmp_path, caplog):
    path = tmp_path / "quadtank.json"
    forge(path, _payload(lambda d: None))
    loop, sink = _loop(path)
    with caplog.at_level(logging.WARNING):
        await loop.cycle()
    assert loop.status.warm_started
    assert [e["kind"] for e in sink.events] == ["warm_start"]
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []


@pytest.mark.parametrize("case", [c for c in ALL if c != "directory"])
async def test_the_loop_ignores_a_hostile_file_with_one_warning_and_starts_cold(
    tmp_path, caplog, case
):
    path = tmp_path / "quadtank.json"
    message = _write_hostile(path, case)
    loop, sink = _loop(path)
    with caplog.at_level(logging.WARNING):
        for _ in range(5):
            await loop.cycle()
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1, warnings
    assert warnings[0].startswith("quadtank: ignoring saved state (")
    assert message in warnings[0] and warnings[0].endswith("): cold start")
    assert [e["kind"] for e in sink.events] == ["state_ignored"]
    assert not loop.status.warm_started
    assert loop.controller is not None and loop.controller.diagnostics.sample == 5
    assert "internal" not in loop.faults.active
    if case == "fifo":
        path.unlink()
    await loop.persistence.final_save()  # the next save replaces the hostile file
    assert "persist" not in loop.faults.active
    assert load_state(path, LOOP)["controller"]["sample"] == 5


async def test_a_directory_as_state_path_cold_starts_and_a_failed_save_is_a_fault(tmp_path, caplog):
    path = tmp_path / "quadtank.json"
    _write_hostile(path, "directory")
    loop, sink = _loop(path)
    with caplog.at_level(logging.WARNING):
        await loop.cycle()
    assert [e["kind"] for e in sink.events] == ["state_ignored"]
    await loop.persistence.final_save()
    assert loop.faults.active["persist"][0].startswith(f"cannot save state to {path}: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["quadtank.json"]  # no temp file


# ------------------------------------------------------------------ saving
def test_a_state_with_nan_is_not_written_and_the_old_file_stays(tmp_path):
    path = tmp_path / "quadtank.json"
    save_state(path, LOOP, {"v": 1.0})
    with pytest.raises(StateFileError, match="state not saved: Out of range float values"):
        save_state(path, LOOP, {"v": np.array([1.0, np.nan])})
    with pytest.raises(StateFileError, match="state not saved: Object of type object"):
        save_state(path, LOOP, {"v": object()})
    assert load_state(path, LOOP) == {"v": 1.0}
    assert [p.name for p in tmp_path.iterdir()] == ["quadtank.json"]


async def test_a_save_that_raises_anything_is_a_fault_not_a_dead_task(tmp_path):
    path = tmp_path / "quadtank.json"
    loop, _ = _loop(path)
    await loop.cycle()
    ctrl = loop.controller
    assert ctrl is not None
    ctrl._bumpless_offset = np.array([np.nan, 0.0])  # how the old failure started
    await loop.persistence.final_save()
    assert "Out of range float values" in loop.faults.active["persist"][0]
    ctrl._bumpless_offset = None
    await loop.persistence.final_save()
    assert "persist" not in loop.faults.active
    assert load_state(path, LOOP)["controller"]["sample"] == 1


def test_stale_temp_files_of_crashed_saves_are_removed(tmp_path):
    path = tmp_path / "quadtank.json"
    save_state(path, LOOP, {"v": 1})
    stale = [tmp_path / ".quadtank.json.k3j_9xq2.tmp", tmp_path / ".quadtank.json.abcdefgh.tmp"]
    for p in stale:
        p.write_text("{")
    keep = [
        tmp_path / ".drone.json.abcdefgh.tmp",  # another loop's
        tmp_path / "quadtank.json.tmp",
        tmp_path / ".quadtank.json.abc.tmp.bak",
    ]
    for p in keep:
        p.write_text("{")
    (tmp_path / ".quadtank.json.dirdirdi.tmp").mkdir()  # not a file: left alone
    assert remove_stale_temp_files(path) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [p.name for p in keep] + ["quadtank.json", ".quadtank.json.dirdirdi.tmp"]
    )
    assert remove_stale_temp_files(tmp_path / "missing" / "x.json") == []


def test_the_loop_removes_stale_temp_files_before_it_starts(tmp_path, caplog):
    path = tmp_path / "quadtank.json"
    stale = tmp_path / ".quadtank.json.zz99zz99.tmp"
    stale.write_text('{"format"')
    loop, _ = _loop(path)
    with caplog.at_level(logging.INFO):
        loop.persistence.prepare()  # what run() does first
    assert not stale.exists()
    assert caplog.messages == [f"quadtank: removed {stale} left by an interrupted save"]


def test_fifo_reads_never_block(tmp_path):
    path = tmp_path / "quadtank.json"
    os.mkfifo(path)

    async def read() -> None:
        with pytest.raises(StateFileError, match="not a regular file"):
            await asyncio.wait_for(asyncio.to_thread(load_state, path, LOOP), timeout=10)

    asyncio.run(read())
