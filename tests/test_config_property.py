"""Mutated loop files: ``apc-gateway check`` exits 0 or 2 with a key path, never a traceback.

Hypothesis mutates the shipped loop files the way a fuzzer (or a tired engineer) would:
keys deleted, values replaced by other types, extreme numbers, NaN/inf strings, huge
strings and arrays, deep nesting, unicode, unknown keys; and, on the text, duplicate
tables, truncation and inserted garbage. Every answer must be exit 0 (with ``ok``) or
exit 2 with one line per problem naming the file and a key (or, for text that is not
TOML, the file and the reason). A few mutated files also go through a real process.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apc_gateway.cli import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SHIPPED = sorted(CONFIGS.glob("*.toml"))
TEXTS = {p.name: p.read_text() for p in SHIPPED}
DATA = {name: tomllib.loads(text) for name, text in TEXTS.items()}

# "FILE: key.path: reason" / "FILE: warning: key.path: reason"; keys never hold ':' or
# spaces here (the unknown keys the strategies add are letters and digits)
KEYED = re.compile(r"^(\(top level\)|[^\s:]+): \S")
FILE_LEVEL = ("not valid TOML: ", "not UTF-8 text", "larger than ")
# a longer hunt: APC_FUZZ_EXAMPLES=5000 ./run python -m pytest tests/test_config_property.py
SCALE = int(os.environ.get("APC_FUZZ_EXAMPLES", "250")) / 250


# ------------------------------------------------------------------ a TOML writer
def _toml_string(s: str) -> str:
    out = json.dumps(s, ensure_ascii=False)  # JSON escapes are TOML basic-string escapes
    return out.replace("\x7f", "\\u007f")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_string(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(data: dict[str, Any]) -> str:
    """One ``key = value`` line per top-level key (tables as inline tables)."""
    return "".join(f"{_toml_string(k)} = {_toml_value(v)}\n" for k, v in data.items())


# ------------------------------------------------------------------ mutations
def _paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


def _nested(depth: int, leaf: Any) -> Any:
    for _ in range(depth):
        leaf = [leaf]
    return leaf


KEY = st.text(st.characters(categories=["L", "N"]), min_size=1, max_size=12)
TEXT = st.text(st.characters(exclude_categories=["Cs"]), max_size=40)
NUMBERS = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, -1, 1, 2**31, 2**63, 10**30, 65536, 70000, 10**9]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e-9, 1e300, -1e300, 5e-324, -0.0, 1e-300, 3.4e38, 1e39]),
)
VALUES = st.one_of(
    NUMBERS,
    st.booleans(),
    TEXT,
    st.sampled_from(["nan", "inf", "-inf", "NaN", "", " ", "1e999", "0x10", "AUTO", "☃"]),
    st.builds(lambda n: "x" * n, st.sampled_from([61, 1000, 100_000])),
    st.lists(NUMBERS, max_size=5),
    st.builds(lambda n: [1.0] * n, st.sampled_from([0, 100, 10_000])),
    st.builds(_nested, st.integers(min_value=2, max_value=120), NUMBERS),
    st.dictionaries(KEY, NUMBERS, max_size=3),
)


def _set(data: Any, path: tuple, value: Any) -> None:
    for p in path[:-1]:
        data = data[p]
    data[path[-1]] = value


def _delete(data: Any, path: tuple) -> None:
    for p in path[:-1]:
        data = data[p]
    del data[path[-1]]


@st.composite
def mutated_data(draw: st.DrawFn) -> tuple[str, dict]:
    name = draw(st.sampled_from(sorted(DATA)))
    data = json.loads(json.dumps(DATA[name]))  # a deep copy
    for _ in range(draw(st.integers(min_value=1, max_value=4))):
        paths = _paths(data)
        kind = draw(st.sampled_from(["set", "set", "delete", "add"]))
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        if kind == "set":
            _set(data, path, draw(VALUES))
        elif kind == "delete":
            _delete(data, path)
        else:
            parent = path[:-1]
            target = data
            for p in parent:
                target = target[p]
            if isinstance(target, dict):
                target[draw(KEY)] = draw(VALUES)
    return name, data


@st.composite
def mutated_text(draw: st.DrawFn) -> str:
    text = TEXTS[draw(st.sampled_from(sorted(TEXTS)))]
    kind = draw(st.sampled_from(["duplicate", "truncate", "insert", "deep", "replace"]))
    lines = text.splitlines(keepends=True)
    if kind == "duplicate":
        headers = [i for i, line in enumerate(lines) if re.match(r"^\[[^\[]", line)]
        i = draw(st.sampled_from(headers))
        end = next((j for j in headers if j > i), len(lines))
        return "".join(lines[:end] + lines[i:end] + lines[end:])
    if kind == "truncate":
        return text[: draw(st.integers(min_value=0, max_value=len(text)))]
    if kind == "insert":
        at = draw(st.integers(min_value=0, max_value=len(lines)))
        junk = draw(st.text(st.characters(exclude_categories=["Cs"]), max_size=30))
        return "".join([*lines[:at], junk + "\n", *lines[at:]])
    if kind == "deep":
        depth = draw(st.sampled_from([10, 300, 5000]))
        return text + f"deep = {'[' * depth}1{']' * depth}\n"
    numbers = list(re.finditer(r"(?<![\w.])-?\d+(\.\d+)?(e[+-]?\d+)?(?![\w.])", text))
    m = draw(st.sampled_from(numbers))
    new = draw(st.sampled_from(["nan", "inf", "1e999", "-0", '"1.0"', "[]", "{}", "1_000_000"]))
    return text[: m.start()] + new + text[m.end() :]


# ------------------------------------------------------------------ the checks
def _assert_answer(path: Path, code: int, out: str, err: str, *, valid_toml: bool) -> None:
    assert "Traceback" not in err and "Traceback" not in out
    assert code in (0, 2), (code, err)
    lines = err.splitlines()
    for line in lines:
        assert line.startswith(f"{path}: "), line
        rest = line[len(f"{path}: ") :].removeprefix("warning: ")
        if not valid_toml and rest.startswith(FILE_LEVEL):
            continue
        assert KEYED.match(rest), line
        assert len(line) < 700, line  # echoed values are cut
    if code == 0:
        assert out.startswith(f"{path}: ok (loop ")
    else:
        assert lines, "exit 2 without a reason"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mutated")


@settings(
    max_examples=int(250 * SCALE),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(case=mutated_data())
def test_check_answers_every_mutated_loop_file(workdir, capsys, case):
    name, data = case
    path = workdir / name
    path.write_text(to_toml(data), encoding="utf-8")
    code = main(["check", str(path)])
    out, err = capsys.readouterr()
    _assert_answer(path, code, out, err, valid_toml=True)


@settings(
    max_examples=int(150 * SCALE),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(text=mutated_text())
def test_check_answers_every_mangled_loop_text(workdir, capsys, text):
    path = workdir / "mangled.toml"
    path.write_text(text, encoding="utf-8")
    code = main(["check", str(path)])
    out, err = capsys.readouterr()
    _assert_answer(path, code, out, err, valid_toml=False)


def test_the_writer_round_trips_every_shipped_file():
    for name, data in DATA.items():
        assert tomllib.loads(to_toml(data)) == data, name


@pytest.mark.parametrize(
    ("mutation", "expected"),
    [
        (
            lambda d: d["controller"]["adaptation"].update(forgeting=0.99),
            "controller.adaptation.forgeting: unknown key (check the spelling); "
            "did you mean 'forgetting'?",
        ),
        (
            lambda d: d["controller"]["adaptation"].update(p0=_nested(100, 1.0)),
            "controller.adaptation.p0" + "[0]" * 6 + ": nested more than 8 levels deep",
        ),
        (
            lambda d: d.update(name="é" * 100_000),
            "name: must start with a letter and hold only letters, digits, '_' and '-' "
            '(<= 64), got "' + "é" * 60 + '"... (100000 characters)',
        ),
        (lambda d: d.update(period_s="nan"), 'period_s: must be a finite number, got "nan"'),
        (
            lambda d: d["outputs"][0].update(range=[0.0, float("inf")]),
            "outputs[0].range[1]: must be a finite number, got Infinity",
        ),
    ],
    ids=["unknown-key", "deep", "unicode-huge", "nan-string", "inf"],
)
def test_a_real_process_answers_with_the_key(tmp_path, mutation, expected):
    data = json.loads(json.dumps(DATA["quadtank-modbus.toml"]))
    mutation(data)
    path = tmp_path / "tank.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "apc_gateway.cli", "check", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [f"{path}: {expected}"]
