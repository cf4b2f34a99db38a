"""Scenarios as data: setpoint schedules, mode requests, parameter changes, noise.

A scenario file (TOML) names a plant and lists timed events in plant seconds::

    name = "tank-min-phase"
    plant = "quadtank"
    params = "paper"          # quadruple-tank parameter set (or a TOML file)
    duration_s = 580
    noise_std = 0.002         # level-sensor noise, V
    seed = 1

    [[events]]
    t = 10
    mode = "AUTO"             # what an HMI writes into the mode register

    [[events]]
    t = 20
    setpoints = { y1 = 6.5 }  # HMI setpoint registers, by output name

    [[events]]
    t = 280
    flow_ratios = { g1 = 0.6 }   # the paper's online valve change

Events may also carry ``output_disturbance = { y1 = 0.3 }`` (a constant offset added to a
measured output from then on). ``plant = "arx"`` is a scenario for a linear model the
user gives (``simulate LOOP --plant identified`` or ``--plant arx:MODEL.toml``): its
setpoints name the loop's outputs; it has no flow ratios. Shipped scenarios live in
``apc_gateway/scenarios/`` (package data).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from apc_gateway.config.loader import ConfigError, validation_lines

__all__ = ["Scenario", "ScenarioEvent", "load_scenario", "scenario_path"]

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"
"""The shipped scenarios (package data, so a wheel or container install has them too)."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ScenarioEvent(_Model):
    """Something that happens at plant time ``t`` (s)."""

    t: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    mode: Literal["MONITOR", "MANUAL", "AUTO", "HOLD"] | None = None
    setpoints: dict[str, Annotated[float, Field(allow_inf_nan=False)]] = {}
    flow_ratios: dict[Literal["g1", "g2"], Annotated[float, Field(ge=0, le=1)]] = {}
    output_disturbance: dict[str, Annotated[float, Field(allow_inf_nan=False)]] = {}


class Scenario(_Model):
    """A named experiment on one plant."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_-]{0,63}$")]
    plant: Literal["quadtank", "drone", "arx"]
    params: str = "paper"
    duration_s: Annotated[float, Field(gt=0, le=1e6)]
    noise_std: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    seed: int = 1
    events: list[ScenarioEvent] = []

    def sorted_events(self) -> list[ScenarioEvent]:
        """Events in time order."""
        return sorted(self.events, key=lambda e: e.t)


def scenario_path(name_or_path: str) -> Path:
    """A shipped scenario by name (``apc_gateway/scenarios/<name>.toml``) or a file path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str) -> Scenario:
    """Load and validate a scenario; errors name the file, the key path and the reason.

    Raises
    ------
    ConfigError
    """
    path = scenario_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a BOM is fine
    except FileNotFoundError:
        shipped = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
        raise ConfigError([f"{path}: no such scenario (shipped: {shipped})"]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})"]) from None
    except IsADirectoryError:
        raise ConfigError([f"{path}: is a directory, not a scenario file"]) from None
    except OSError as exc:
        raise ConfigError([f"{path}: cannot be read ({exc.strerror or exc})"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{path}: not valid TOML: {exc}"]) from None
    except RecursionError:
        raise ConfigError([f"{path}: not valid TOML: nested too deeply"]) from None
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        lines = validation_lines(exc, data, Scenario)
        raise ConfigError([f"{path}: {line}" for line in lines]) from None
