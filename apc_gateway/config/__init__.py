"""Loop configuration: one validated, frozen :class:`LoopConfig` per operator file."""

from .loader import ConfigError, config_json_schema, load_loop_config, load_loop_configs
from .models import (
    AdaptationConfig,
    ControllerConfig,
    DriverConfig,
    HeartbeatConfig,
    InputSignal,
    LoopConfig,
    ModbusPlant,
    ModeConfig,
    OutputSignal,
    PersistenceConfig,
    PriorModel,
    Register,
    TelemetryConfig,
)

__all__ = [
    "AdaptationConfig",
    "ConfigError",
    "ControllerConfig",
    "DriverConfig",
    "HeartbeatConfig",
    "InputSignal",
    "LoopConfig",
    "ModbusPlant",
    "ModeConfig",
    "OutputSignal",
    "PersistenceConfig",
    "PriorModel",
    "Register",
    "TelemetryConfig",
    "config_json_schema",
    "load_loop_config",
    "load_loop_configs",
]
