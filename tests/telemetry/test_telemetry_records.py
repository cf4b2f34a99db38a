"""The wire contract: key expressions, record builders, JSON encoding, JSON Schemas."""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apc_gateway.fieldbus.base import Quality
from apc_gateway.telemetry import records

# --------------------------------------------------------------------------------------
# a tiny JSON Schema (2020-12) validator for exactly the subset our schemas use
# --------------------------------------------------------------------------------------
_ANNOTATIONS = {"$schema", "$id", "$defs", "title", "description"}
_ASSERTIONS = {
    "type",
    "const",
    "enum",
    "required",
    "properties",
    "additionalProperties",
    "propertyNames",
    "pattern",
    "minimum",
    "minLength",
    "$ref",
}


def _type_ok(value: Any, name: str) -> bool:
    if name == "object":
        return isinstance(value, dict)
    if name == "string":
        return isinstance(value, str)
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, int | float) and not isinstance(value, bool)
    if name == "null":
        return value is None
    raise AssertionError(f"validator does not know type {name!r}")


def schema_errors(value: Any, schema: dict[str, Any], root: dict[str, Any], path: str = "$"):
    """Yield one message per violation (raises on keywords the validator doesn't know)."""
    unknown = set(schema) - _ANNOTATIONS - _ASSERTIONS
    assert not unknown, f"schema uses keywords the test validator ignores: {unknown}"
    if "$ref" in schema:
        ref = schema["$ref"]
        assert ref.startswith("#/$defs/"), ref
        yield from schema_errors(value, root["$defs"][ref.split("/")[-1]], root, path)
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_type_ok(value, t) for t in types):
            yield f"{path}: {value!r} is not of type {types}"
            return
    if "const" in schema and value != schema["const"]:
        yield f"{path}: {value!r} != const {schema['const']!r}"
    if "enum" in schema and value not in schema["enum"]:
        yield f"{path}: {value!r} not in {schema['enum']}"
    if isinstance(value, str):
        if "pattern" in schema and re.search(schema["pattern"], value) is None:
            yield f"{path}: {value!r} does not match {schema['pattern']}"
        if "minLength" in schema and len(value) < schema["minLength"]:
            yield f"{path}: {value!r} shorter than {schema['minLength']}"
    if (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and "minimum" in schema
        and value < schema["minimum"]
    ):
        yield f"{path}: {value!r} < {schema['minimum']}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                yield f"{path}: missing {key!r}"
        props = schema.get("properties", {})
        for key, item in value.items():
            if "propertyNames" in schema:
                yield from schema_errors(key, schema["propertyNames"], root, f"{path}.<{key}>")
            if key in props:
                yield from schema_errors(item, props[key], root, f"{path}.{key}")
            elif schema.get("additionalProperties") is False:
                yield f"{path}: unexpected property {key!r}"
            elif isinstance(schema.get("additionalProperties"), dict):
                sub = schema["additionalProperties"]
                yield from schema_errors(item, sub, root, f"{path}.{key}")


def validate(value: Any, schema: dict[str, Any]) -> list[str]:
    return list(schema_errors(value, schema, schema))


def wire(record: dict[str, Any]) -> Any:
    """What a subscriber decodes."""
    return json.loads(records.encode(record))


# --------------------------------------------------------------------------------------
def telemetry(**over: Any) -> dict[str, Any]:
    fields: dict[str, Any] = {
        "site": "plant1",
        "loop": "tanks",
        "seq": 7,
        "time": 1_700_000_000.25,
        "cycle": 42,
        "mode": "AUTO",
        "y": {"h1": 6.0, "h2": 5.5},
        "ysp": {"h1": 6.5, "h2": 6.0},
        "u": {"v1": 3.0, "v2": 2.9},
        "quality": {"h1": "GOOD", "h2": "UNCERTAIN"},
        "prediction_error": {"h1": 0.01, "h2": -0.002},
        "trace_p": 11.0,
        "resets": 1,
        "latency_ms": 0.4,
        "overruns": 0,
        "noise_std": {"h1": 0.002, "h2": None},
        "dropped": 3,
    }
    fields.update(over)
    return records.telemetry_record(**fields)


def event(**over: Any) -> dict[str, Any]:
    fields: dict[str, Any] = {
        "site": "plant1",
        "loop": "tanks",
        "seq": 0,
        "time": 1_700_000_000.5,
        "kind": "covariance_reset",
        "severity": "warning",
        "message": "prediction error 0.8 > 0.5",
        "data": {"error": 0.8, "limit": 0.5},
    }
    fields.update(over)
    return records.event_record(**fields)


def test_records_validate_against_their_schemas() -> None:
    assert validate(wire(telemetry()), records.TELEMETRY_JSON_SCHEMA) == []
    assert validate(wire(event()), records.EVENT_JSON_SCHEMA) == []
    assert validate(wire(event(data=None)), records.EVENT_JSON_SCHEMA) == []


def test_required_lists_every_property() -> None:
    for schema in (records.TELEMETRY_JSON_SCHEMA, records.EVENT_JSON_SCHEMA):
        assert set(schema["required"]) == set(schema["properties"])
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        json.dumps(schema)  # the schemas themselves are JSON


def test_builders_emit_exactly_the_schema_fields() -> None:
    assert list(telemetry()) == records.TELEMETRY_JSON_SCHEMA["required"]
    assert list(event()) == records.EVENT_JSON_SCHEMA["required"]
    assert telemetry()["schema"] == records.TELEMETRY_SCHEMA == "apc-gateway/telemetry/1"
    assert event()["schema"] == records.EVENT_SCHEMA == "apc-gateway/event/1"


def test_validator_catches_what_the_schema_forbids() -> None:
    ok = wire(telemetry())
    missing = {k: v for k, v in ok.items() if k != "cycle"}
    assert any("missing 'cycle'" in e for e in validate(missing, records.TELEMETRY_JSON_SCHEMA))
    assert validate({**ok, "extra": 1}, records.TELEMETRY_JSON_SCHEMA)
    assert validate({**ok, "mode": "RUN"}, records.TELEMETRY_JSON_SCHEMA)
    assert validate({**ok, "seq": -1}, records.TELEMETRY_JSON_SCHEMA)
    assert validate({**ok, "seq": True}, records.TELEMETRY_JSON_SCHEMA)
    assert validate({**ok, "y": {"h1": "6"}}, records.TELEMETRY_JSON_SCHEMA)
    assert validate({**ok, "quality": {"h1": "OK"}}, records.TELEMETRY_JSON_SCHEMA)
    assert validate({**ok, "site": "a/b"}, records.TELEMETRY_JSON_SCHEMA)
    assert validate({**ok, "schema": "apc-gateway/telemetry/2"}, records.TELEMETRY_JSON_SCHEMA)
    ev = wire(event())
    assert validate({**ev, "kind": "Fault!"}, records.EVENT_JSON_SCHEMA)
    assert validate({**ev, "severity": "fatal"}, records.EVENT_JSON_SCHEMA)
    assert validate({**ev, "data": []}, records.EVENT_JSON_SCHEMA)


def test_non_finite_numbers_become_null_and_still_validate() -> None:
    rec = telemetry(
        y={"h1": math.nan, "h2": None},
        ysp={"h1": math.inf},
        u={"v1": -math.inf},
        prediction_error={"h1": math.nan},
        trace_p=math.nan,
    )
    decoded = wire(rec)
    assert decoded["y"] == {"h1": None, "h2": None}
    assert decoded["ysp"] == {"h1": None}
    assert decoded["u"] == {"v1": None}
    assert decoded["trace_p"] is None
    assert validate(decoded, records.TELEMETRY_JSON_SCHEMA) == []
    assert b"NaN" not in records.encode(rec) and b"Infinity" not in records.encode(rec)


def test_numpy_and_enum_values_are_converted() -> None:
    class Op(enum.Enum):  # the runtime's mode enum, as far as the records care
        AUTO = "auto"

    rec = telemetry(
        seq=np.int64(3),
        cycle=np.uint32(5),
        mode=Op.AUTO,
        y={"h1": np.float32(1.5), "h2": np.float64(np.nan)},
        quality={"h1": Quality.GOOD, "h2": Quality.BAD},
        trace_p=np.float64(2.0),
    )
    decoded = wire(rec)
    assert decoded["mode"] == "AUTO"
    assert decoded["quality"] == {"h1": "GOOD", "h2": "BAD"}
    assert decoded["y"] == {"h1": 1.5, "h2": None}
    assert type(rec["seq"]) is int and type(rec["y"]["h1"]) is float
    assert validate(decoded, records.TELEMETRY_JSON_SCHEMA) == []


def test_encode_is_compact_utf8_and_converts_nested_numpy() -> None:
    @dataclasses.dataclass
    class Diag:
        theta: np.ndarray
        quality: Quality

    state = {
        "theta": np.array([[1.0, np.nan], [np.inf, 2]]),
        "n": np.int16(4),
        "flag": np.bool_(True),
        "diag": Diag(np.arange(3), Quality.UNCERTAIN),
        "label": "Füllstand",
        "tuple": (1, 2.5),
    }
    raw = records.encode(state)
    assert b" " not in raw
    assert "Füllstand".encode() in raw
    assert json.loads(raw) == {
        "theta": [[1.0, None], [None, 2.0]],
        "n": 4,
        "flag": True,
        "diag": {"theta": [0, 1, 2], "quality": "UNCERTAIN"},
        "label": "Füllstand",
        "tuple": [1, 2.5],
    }


@pytest.mark.parametrize("bad", [object(), {1: "x"}, {1.5}, b"bytes"])
def test_encode_refuses_what_json_cannot_carry(bad: Any) -> None:
    with pytest.raises(TypeError):
        records.encode({"x": bad})


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"mode": "RUN"}, "mode"),
        ({"quality": {"h1": "OK"}}, "quality"),
        ({"quality": ["GOOD"]}, "quality"),
        ({"latency_ms": math.nan}, "latency_ms"),
        ({"latency_ms": -1.0}, "latency_ms"),
        ({"time": math.inf}, "time"),
        ({"seq": -1}, "seq"),
        ({"resets": 1.5}, "resets"),
        ({"overruns": True}, "overruns"),
        ({"y": [1.0]}, "y"),
        ({"u": {"v1": "high"}}, "u"),
        ({"site": "plant 1"}, "site"),
        ({"loop": "tanks/1"}, "loop"),
        ({"loop": "*"}, "loop"),
    ],
)
def test_telemetry_record_rejects_values_outside_the_schema(
    over: dict[str, Any], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        telemetry(**over)


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"kind": "ModeChange"}, "kind"),
        ({"kind": ""}, "kind"),
        ({"severity": "fatal"}, "severity"),
        ({"message": 3}, "message"),
        ({"data": [1]}, "data"),
    ],
)
def test_event_record_rejects_values_outside_the_schema(over: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        event(**over)


def test_key_expressions() -> None:
    assert records.telemetry_key("plant1", "tanks") == "apc/plant1/tanks/telemetry"
    assert records.events_key("plant1", "tanks") == "apc/plant1/tanks/events"
    assert records.alive_key("plant1", "tanks") == "apc/plant1/tanks/alive"
    assert records.state_key("plant1", "tanks") == "apc/plant1/tanks/state"
    assert records.telemetry_key(None, None) == "apc/*/*/telemetry"
    assert records.events_key("plant1", None) == "apc/plant1/*/events"
    with pytest.raises(ValueError, match="stream"):
        records.key_expr("a", "b", "metrics")


@pytest.mark.parametrize("name", ["", "a/b", "a*", "a b", "$x", "ü", "a.b", None, 3])
def test_invalid_names_are_refused_clearly(name: Any) -> None:
    with pytest.raises(ValueError, match="letters, digits"):
        records.validate_name(name, "loop")


def test_the_wire_contract_imports_no_messaging_library() -> None:
    code = "import sys, apc_gateway.telemetry.records; print('zenoh' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert proc.stdout.strip() == "False", proc.stderr


_names = st.from_regex(r"[A-Za-z0-9_-]{1,12}", fullmatch=True)
_values = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True), st.integers(-9, 9))
_signals = st.dictionaries(st.text(min_size=1, max_size=8), _values, max_size=4)


@settings(max_examples=60, deadline=None)
@given(
    site=_names,
    loop=_names,
    seq=st.integers(0, 2**40),
    mode=st.sampled_from(records.MODES),
    y=_signals,
    u=_signals,
    q=st.dictionaries(st.text(min_size=1, max_size=8), st.sampled_from(list(Quality)), max_size=4),
    trace=_values,
    latency=st.floats(0, 1e4),
)
def test_any_generated_telemetry_record_validates(
    site: str,
    loop: str,
    seq: int,
    mode: str,
    y: dict[str, Any],
    u: dict[str, Any],
    q: dict[str, Quality],
    trace: Any,
    latency: float,
) -> None:
    rec = records.telemetry_record(
        site=site,
        loop=loop,
        seq=seq,
        time=1.7e9,
        cycle=seq,
        mode=mode,
        y=y,
        ysp=y,
        u=u,
        quality=q,
        prediction_error=y,
        trace_p=trace,
        resets=0,
        latency_ms=latency,
        overruns=0,
        noise_std=u,
        dropped=0,
    )
    assert validate(wire(rec), records.TELEMETRY_JSON_SCHEMA) == []


@settings(max_examples=60, deadline=None)
@given(
    kind=st.from_regex(r"[a-z][a-z0-9_]{0,15}", fullmatch=True),
    severity=st.sampled_from(records.SEVERITIES),
    message=st.text(max_size=40),
    data=st.dictionaries(st.text(max_size=6), _values, max_size=4),
)
def test_any_generated_event_validates(
    kind: str, severity: str, message: str, data: dict[str, Any]
) -> None:
    rec = records.event_record(
        site="s", loop="l", seq=1, time=1.7e9, kind=kind, severity=severity, message=message,
        data=data,
    )  # fmt: skip
    assert validate(wire(rec), records.EVENT_JSON_SCHEMA) == []


def test_the_documented_examples_and_fields_match_the_schemas() -> None:
    doc = (Path(__file__).parents[2] / "docs" / "telemetry.md").read_text(encoding="utf-8")
    examples = [json.loads(block) for block in re.findall(r"```json\n(.*?)```", doc, re.S)]
    by_schema = {ex["schema"]: ex for ex in examples}
    assert validate(by_schema[records.TELEMETRY_SCHEMA], records.TELEMETRY_JSON_SCHEMA) == []
    assert validate(by_schema[records.EVENT_SCHEMA], records.EVENT_JSON_SCHEMA) == []
    for schema in (records.TELEMETRY_JSON_SCHEMA, records.EVENT_JSON_SCHEMA):
        for name in schema["properties"]:
            assert f"`{name}`" in doc, f"docs/telemetry.md does not describe {name!r}"


def test_a_cycle_record_encodes_to_the_bytes_of_the_validated_record() -> None:
    from apc_gateway.telemetry.base import CycleRecord
    from apc_gateway.telemetry.records import encode_cycle_record

    fields = CycleRecord(
        time=1.7e9 + 0.25,
        cycle=12,
        mode="AUTO",
        y={"y1": 5.5, "y2": None},
        ysp={"y1": 5.0, "y2": 3.5},
        u={"v1": 2.5, "v2": 0.0},
        quality={"y1": "GOOD", "y2": "BAD"},
        prediction_error={"y1": 0.01, "y2": None},
        trace_p=3.25,
        resets=1,
        latency_ms=0.75,
        overruns=0,
        noise_std={"y1": 0.002, "y2": None},
    )
    direct = encode_cycle_record(fields, "lab", "tank", 7, 3, 1.0)
    record = records.telemetry_record(site="lab", loop="tank", seq=7, dropped=3, **fields)
    validated = records.encode(record)
    assert direct == validated
    no_time = CycleRecord({k: v for k, v in fields.items() if k != "time"})
    assert json.loads(encode_cycle_record(no_time, "lab", "tank", 7, 3, 42.0))["time"] == 42.0
    with pytest.raises(ValueError):
        encode_cycle_record(CycleRecord(fields, trace_p=float("nan")), "lab", "tank", 7, 3, 1.0)
