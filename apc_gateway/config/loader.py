"""Load and validate loop files; every error names the file, the key path and the reason."""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from .models import LoopConfig

__all__ = ["ConfigError", "config_json_schema", "load_loop_config", "load_loop_configs"]


class ConfigError(ValueError):
    """A loop file is unreadable or invalid; ``errors`` holds one line per problem."""

    def __init__(self, errors: Sequence[str]) -> None:
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


def _key_path(loc: tuple[int | str, ...]) -> str:
    parts: list[str] = []
    for k, item in enumerate(loc):
        if k > 0 and loc[k - 1] == "plant" and item in ("modbus", "opcua"):
            continue  # the tag of the protocol union, not a key of the file
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif item in ("function-after", "function-before") or str(item).startswith(
            ("function-", "tagged-union", "union[")
        ):
            continue
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "(top level)"


_LEADING_PATH = re.compile(r"^([A-Za-z_][\w]*(?:\[\d+\]|\.[A-Za-z_][\w]*)*): ")

_NAME_RULE = "must start with a letter and hold only letters, digits, '_' and '-' (<= 64)"


def _describe(err: dict) -> str:
    """One short reason for a pydantic error, with the offending value."""
    kind = str(err.get("type", ""))
    ctx = err.get("ctx") or {}
    has_input = "input" in err and not isinstance(err["input"], dict | list)
    got = f", got {json.dumps(err['input'], default=str)}" if has_input else ""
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
    if kind == "union_tag_invalid":
        return f"protocol must be one of {ctx.get('expected_tags')}, got {ctx.get('tag')!r}"
    if kind == "union_tag_not_found":
        return "protocol is missing (modbus or opcua)"
    if kind == "extra_forbidden":
        return "unknown key (check the spelling)"
    if kind == "missing":
        return "required key is missing"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')}{got}"
    if kind == "string_pattern_mismatch":
        return f"{_NAME_RULE}{got}"
    if kind in ("int_parsing", "int_type", "int_from_float"):
        return f"must be a whole number{got}"
    if kind in ("float_parsing", "float_type"):
        return f"must be a number{got}"
    if kind == "finite_number":
        return f"must be a finite number{got}"
    if kind in ("bool_parsing", "bool_type"):
        return f"must be true or false{got}"
    if kind in ("string_type",):
        return f"must be a string{got}"
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    return msg if "got" in msg else f"{msg}{got}"


def load_loop_config(path: str | Path) -> LoopConfig:
    """Read and validate one loop file.

    Raises
    ------
    ConfigError
        With lines like ``configs/tank.toml: controller.horizon: Input should be greater
        than or equal to 1, got 0``.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError([f"{p}: no such file"]) from None
    except IsADirectoryError:
        raise ConfigError([f"{p}: is a directory, not a loop file"]) from None
    except PermissionError:
        raise ConfigError([f"{p}: permission denied"]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{p}: not valid TOML: {exc}"]) from None
    try:
        return LoopConfig.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors(include_url=False):
            where = _key_path(tuple(err["loc"]))
            reason = _describe(dict(err))
            # cross-checks of the whole file name their own key path: "a.b[0].c: reason"
            m = _LEADING_PATH.match(reason)
            if where == "(top level)" and m:
                where, reason = m.group(1), reason[m.end() :]
            lines.append(f"{p}: {where}: {reason}")
        raise ConfigError(lines) from None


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
