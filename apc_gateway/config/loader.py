"""Load and validate loop files; every error names the file, the key path and the reason."""

from __future__ import annotations

import difflib
import json
import re
import tomllib
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from .models import _ENDPOINT, _ENV_NAME, _NAME, _OPCUA_ENDPOINT, LoopConfig

__all__ = [
    "MAX_FILE_BYTES",
    "MAX_SHOWN",
    "ConfigError",
    "config_json_schema",
    "cut",
    "load_loop_config",
    "load_loop_configs",
    "validation_lines",
]


class ConfigError(ValueError):
    """A loop file is unreadable or invalid; ``errors`` holds one line per problem."""

    def __init__(self, errors: Sequence[str]) -> None:
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


MAX_FILE_BYTES = 4 << 20
"""Largest loop file read (a loop file with 64 outputs and order 10 is about 1 MiB)."""

MAX_SHOWN = 60
"""Longest echo of a bad value in a message (longer ones are cut with an ellipsis)."""

_MAX_DEPTH = 8  # tables and arrays: the prior matrices are the deepest, at 4 levels


def cut(text: str, limit: int = MAX_SHOWN) -> str:
    """Return ``text`` or its first ``limit`` characters, an ellipsis and its length."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _join(parts: list[str]) -> str:
    return "".join(parts) or "(top level)"


def _resolve(loc: tuple[int | str, ...], data: Any, kind: str) -> tuple[str, list[tuple]]:
    """The key path of ``loc`` in the file, without pydantic's internal labels.

    Returns the path and the union branches on the way: ``(path, label, input)`` for each
    label that is not a key of the file (``DriverConfig``, ``list[...]``, a protocol tag).
    """
    parts: list[str] = []
    branches: list[tuple] = []
    cur: Any = data
    for k, item in enumerate(loc):
        if isinstance(item, int):
            parts.append(f"[{item}]")
            cur = cur[item] if isinstance(cur, list) and 0 <= item < len(cur) else None
        elif isinstance(cur, dict) and item in cur:
            parts.append(("." if parts else "") + _key(item))
            cur = cur[item]
        elif (k == len(loc) - 1 and kind == "missing") or cur is None:
            parts.append(("." if parts else "") + _key(item))
            cur = None
        else:  # a label of pydantic's, not a key of the file
            branches.append((_join(parts), str(item), cur))
    return _join(parts), branches


def _branch_kind(label: str) -> str:
    if re.match(r"^(list|tuple|set|frozenset)\[", label):
        return "list"
    if label.startswith("dict[") or re.fullmatch(r"[A-Z]\w*", label):
        return "table"
    return "scalar"


def _value_kind(value: Any) -> str:
    return "list" if isinstance(value, list) else "table" if isinstance(value, dict) else "scalar"


def _shown(value: Any) -> str:
    """A value as JSON; a string longer than :data:`MAX_SHOWN` is cut (original length)."""
    if isinstance(value, str) and len(value) > MAX_SHOWN:
        head = _printable(json.dumps(value[:MAX_SHOWN], ensure_ascii=False))
        return f"{head}... ({len(value)} characters)"
    return cut(_printable(json.dumps(value, default=str, ensure_ascii=False)))


def _printable(text: str) -> str:
    """Escape what a terminal or a journal would not show as one line (NEL, U+2028, ...)."""
    if text.isprintable():
        return text
    return "".join(
        c if c.isprintable() else f"\\u{ord(c):04x}" if ord(c) < 0x10000 else f"\\U{ord(c):08x}"
        for c in text
    )


def _key(name: object) -> str:
    """A key as written in a path: bare when it is one, else quoted (and cut)."""
    text = str(name)
    if re.fullmatch(r"[A-Za-z0-9_-]+", text):
        return text
    return _shown(text)


_LEADING_PATH = re.compile(r"^([A-Za-z_][\w]*(?:\[\d+\]|\.[A-Za-z_][\w]*)*): ")

_PATTERN_RULES = {
    _NAME: "must start with a letter and hold only letters, digits, '_' and '-' (<= 64)",
    _ENDPOINT: 'must be a zenoh endpoint <protocol>/<address>, e.g. "tcp/127.0.0.1:7447"',
    _OPCUA_ENDPOINT: "must be opc.tcp://HOST[:PORT][/PATH]",
    _ENV_NAME: "must be an environment variable name (letters, digits, '_')",
}


def _describe(err: dict) -> str:
    """One short reason for a pydantic error, with the offending value (cut)."""
    kind = str(err.get("type", ""))
    ctx = err.get("ctx") or {}
    has_input = "input" in err and not isinstance(err["input"], dict | list)
    got = f", got {_shown(err['input'])}" if has_input else ""
    bounds = {
        "greater_than_equal": (">=", "ge"),
        "greater_than": (">", "gt"),
        "less_than_equal": ("<=", "le"),
        "less_than": ("<", "lt"),
    }
    if kind in bounds:
        op, key = bounds[kind]
        bound = ctx.get(key)
        shown = f"{bound:g}" if isinstance(bound, int | float) else str(bound)
        return f"must be {op} {shown}{got}"
    simple = {
        "union_tag_not_found": "protocol is missing (modbus or opcua)",
        "extra_forbidden": "unknown key (check the spelling)",
        "missing": "required key is missing",
        "finite_number": f"must be a finite number{got}",
        "string_type": f"must be a string{got}",
        "model_type": f"must be a table{got}",
        "model_attributes_type": f"must be a table{got}",
        "dict_type": f"must be a table{got}",
        "list_type": f"must be a list{got}",
        "tuple_type": f"must be a list{got}",
    }
    if kind in simple:
        return simple[kind]
    if kind == "string_pattern_mismatch":
        rule = _PATTERN_RULES.get(str(ctx.get("pattern")), f"must match {ctx.get('pattern')}")
        return f"{rule}{got}"
    if kind == "union_tag_invalid":
        return (
            f"protocol must be one of {ctx.get('expected_tags')}, got {cut(repr(ctx.get('tag')))}"
        )
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')}{got}"
    if kind in ("int_parsing", "int_type", "int_from_float", "int_parsing_size"):
        return f"must be a whole number{got}"
    if kind in ("float_parsing", "float_type"):
        return f"must be a number{got}"
    if kind in ("bool_parsing", "bool_type"):
        return f"must be true or false{got}"
    if kind in ("too_short", "too_long"):
        word, key = ("at least", "min_length") if kind == "too_short" else ("at most", "max_length")
        return f"must have {word} {ctx.get(key)} entries, got {ctx.get('actual_length')}"
    if kind == "string_too_short":
        return "must not be empty"
    if kind == "string_too_long":
        size = len(err["input"]) if isinstance(err.get("input"), str) else "more"
        return f"must be at most {ctx.get('max_length')} characters, got {size}"
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    return msg if "got" in msg else f"{msg}{got}"


def _models_in(tp: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (through unions, lists, Annotated)."""
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return [tp]
    out: list[type[BaseModel]] = []
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _models_in(typing.get_args(tp)[0])
    if origin in (typing.Union, types.UnionType, list, tuple, dict) or origin is not None:
        for arg in typing.get_args(tp):
            for m in _models_in(arg):
                if m not in out:
                    out.append(m)
    return out


def _keys_at(model: type[BaseModel], loc: Sequence[Any]) -> list[str]:
    """The keys the table at `loc` (a pydantic error location) may hold, [] if unknown."""
    candidates = [model]
    for part in loc:
        if isinstance(part, int):
            continue
        having = [m for m in candidates if part in m.model_fields]
        if having:
            candidates = [
                sub for m in having for sub in _models_in(m.model_fields[part].annotation)
            ]
        # else: a union branch label ("modbus", "list[DriverConfig]"): same candidates
    return sorted({key for m in candidates for key in m.model_fields})


def _unknown_key_hint(model: type[BaseModel] | None, loc: Sequence[Any]) -> str:
    """``"; did you mean 'host'?"`` for a misspelt key, else ``""``."""
    if model is None or not loc or not isinstance(loc[-1], str):
        return ""
    close = difflib.get_close_matches(loc[-1], _keys_at(model, loc[:-1]), n=2, cutoff=0.6)
    return f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""


def validation_lines(
    exc: ValidationError, data: Any, model: type[BaseModel] | None = None
) -> list[str]:
    """``key.path: reason`` lines of a pydantic error on ``data`` (one union branch each).

    Parameters
    ----------
    exc : pydantic.ValidationError
    data : Any
        The parsed file the model was validated from (key paths are resolved in it).
    model : pydantic model class, optional
        The model validated; with it an unknown key also gets the closest known keys of
        its table (``unknown key (check the spelling); did you mean 'host'?``).
    """
    errors = []
    for err in exc.errors(include_url=False):
        path, branches = _resolve(tuple(err["loc"]), data, str(err.get("type", "")))
        errors.append((path, branches, dict(err)))
    # A union (``A | list[A]``) reports every branch it tried: keep the branch that fits
    # the value in the file; when none does, say once what the value may be.
    labels: dict[str, set[str]] = {}
    for _, branches, _ in errors:
        for at, label, _ in branches:
            labels.setdefault(at, set()).add(label)
    unions = {at for at, seen in labels.items() if len(seen) > 1}
    lines: list[str] = []
    collapsed: dict[str, list[str]] = {}
    for path, branches, err in errors:
        union = next(((at, lb, v) for at, lb, v in branches if at in unions), None)
        if union is not None:
            at, label, value = union
            fits = {_branch_kind(lb) for lb in labels[at]}
            if _value_kind(value) in fits:
                if _branch_kind(label) != _value_kind(value):
                    continue
            else:
                kind = _branch_kind(label)
                what = {"list": "a list", "table": "a table"}.get(kind)
                if what is None:
                    m = re.match(r"must be (.+?)(, got .*)?$", _describe(err))
                    what = m.group(1) if m else "a value"
                collapsed.setdefault(at, [])
                if what not in collapsed[at]:
                    collapsed[at].append(what)
                    if len(collapsed[at]) == 1:
                        lines.append(f"\0{at}")
                continue
        described = _describe(err)
        if err.get("type") == "extra_forbidden":
            described += _unknown_key_hint(model, tuple(err["loc"]))
        for reason in described.split("\n"):
            where = path
            m = _LEADING_PATH.match(reason)
            if m:  # a cross-check names its own key path: "a.b[0].c: reason"
                sub = m.group(1)
                where = (
                    sub if where == "(top level)" else where + ("" if sub[0] == "[" else ".") + sub
                )
                reason = reason[m.end() :]
            lines.append(f"{where}: {reason}")
    out = []
    for line in lines:
        if line.startswith("\0"):
            at = line[1:]
            value = _resolve_value(data, at)
            out.append(f"{at}: must be {' or '.join(collapsed[at])}, got {_shown(value)}")
        else:
            out.append(line)
    return out


def _resolve_value(data: Any, path: str) -> Any:
    cur = data
    for key, index in re.findall(r"\.?([A-Za-z_]\w*)|\[(\d+)\]", path):
        if key:
            cur = cur.get(key) if isinstance(cur, dict) else None
        else:
            cur = cur[int(index)] if isinstance(cur, list) and int(index) < len(cur) else None
    return cur


def _too_deep(data: Any) -> str | None:
    """The key path of the first value nested deeper than a loop file can be, or None."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:
        value, path, depth = stack.pop()
        if depth > _MAX_DEPTH:
            return path or "(top level)"
        if isinstance(value, dict):
            stack.extend(
                (v, f"{path}.{_key(k)}" if path else _key(k), depth + 1) for k, v in value.items()
            )
        elif isinstance(value, list):
            stack.extend((v, f"{path}[{i}]", depth + 1) for i, v in enumerate(value))
    return None


def _read(p: Path) -> dict:
    try:
        if p.exists() and not (p.is_file() or p.is_dir()):  # a FIFO would block the read
            raise ConfigError([f"{p}: not a regular file"])
        with p.open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError([f"{p}: no such file"]) from None
    except IsADirectoryError:
        raise ConfigError([f"{p}: is a directory, not a loop file"]) from None
    except PermissionError:
        raise ConfigError([f"{p}: permission denied"]) from None
    except OSError as exc:
        raise ConfigError([f"{p}: cannot be read ({exc.strerror or exc})"]) from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError([f"{p}: larger than {MAX_FILE_BYTES >> 20} MiB: not a loop file"])
    try:
        text = raw.decode("utf-8-sig")  # a BOM (Windows editors) is not part of the TOML
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})"]) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{p}: not valid TOML: {cut(str(exc), 200)}"]) from None
    except RecursionError:
        raise ConfigError([f"{p}: not valid TOML: arrays or tables nested too deeply"]) from None


def load_loop_config(path: str | Path) -> LoopConfig:
    """Read and validate one loop file.

    Raises
    ------
    ConfigError
        With lines like ``configs/tank.toml: controller.horizon: must be >= 1, got 0``
        (file, key path, reason; a bad value is echoed cut to :data:`MAX_SHOWN` characters).
    """
    p = Path(path)
    data = _read(p)
    deep = _too_deep(data)
    if deep is not None:
        raise ConfigError([f"{p}: {deep}: nested more than {_MAX_DEPTH} levels deep"])
    try:
        return LoopConfig.model_validate(data)
    except ValidationError as exc:
        lines = validation_lines(exc, data, LoopConfig)
        raise ConfigError([f"{p}: {line}" for line in lines]) from None
    except RecursionError:  # defensive: _too_deep bounds the nesting
        raise ConfigError([f"{p}: (top level): nested too deeply"]) from None


def load_loop_configs(paths: Sequence[str | Path]) -> list[LoopConfig]:
    """Load several loop files; collect every error; loop names must be unique."""
    configs: list[LoopConfig] = []
    errors: list[str] = []
    seen: dict[str, str] = {}
    for path in paths:
        try:
            cfg = load_loop_config(path)
        except ConfigError as exc:
            errors.extend(exc.errors)
            continue
        if cfg.name in seen:
            errors.append(f"{path}: name: loop {cfg.name!r} is also defined in {seen[cfg.name]}")
        seen[cfg.name] = str(path)
        configs.append(cfg)
    if errors:
        raise ConfigError(errors)
    return configs


def config_json_schema() -> dict:
    """JSON Schema of the loop file format (for editors)."""
    schema = LoopConfig.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "apc-gateway loop file"
    return schema
