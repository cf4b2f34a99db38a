"""Which fieldbus signals a loop reads and writes, derived from its config.

The loop addresses signals by name; the composition root maps each name to a Modbus
register or an OPC UA node. Names of the auxiliary signals are derived from the loop's
signal names so they can never collide (``:`` is not allowed in a signal name).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from apc_gateway.config.models import LoopConfig

__all__ = ["ACK", "HEARTBEAT", "MODE", "PLANT_TIME", "SignalPlan", "limit_signal"]

MODE = ":mode"
"""Name of the mode register signal."""

HEARTBEAT = ":heartbeat"
"""Name of the heartbeat register signal."""

ACK = ":ack"
"""Name of the acknowledge register signal (HMI -> gateway, reset to 0 by the gateway)."""


PLANT_TIME = ":plant_time"
"""Name of the plant's clock signal (emulators and simulators publish one)."""


def setpoint_signal(output: str) -> str:
    """Name of the setpoint signal of an output."""
    return f"{output}:sp"


def limit_signal(output: str, which: str) -> str:
    """Name of an output's operator limit signal (``which``: ``"lo"`` or ``"hi"``)."""
    return f"{output}:{which}"


def applied_signal(inp: str) -> str:
    """Name of the read-back of the input the plant really applies."""
    return f"{inp}:applied"


@dataclass(frozen=True)
class SignalPlan:
    """The loop's signals by role (names as used in :class:`~apc_gateway.fieldbus.Reading`).

    Attributes
    ----------
    outputs, inputs : tuple of str
        Controlled and manipulated variables, in controller order.
    setpoints : dict
        Output name -> setpoint signal name, for outputs with an HMI setpoint.
    applied : dict
        Input name -> read-back signal name, for inputs with one.
    mode, heartbeat, ack, plant_time : str or None
        Signal names, or None when not configured.
    limits : dict
        ``(output, "lo" | "hi")`` -> signal name, for the operator limits with an HMI
        register or node.
    """

    outputs: tuple[str, ...]
    inputs: tuple[str, ...]
    setpoints: dict[str, str]
    applied: dict[str, str]
    mode: str | None
    heartbeat: str | None
    ack: str | None = None
    limits: dict[tuple[str, str], str] = field(default_factory=dict)
    plant_time: str | None = None

    @classmethod
    def from_config(cls, config: LoopConfig, *, plant_time: bool = False) -> SignalPlan:
        """Derive the plan of a loop file.

        ``plant_time``: also read the plant's clock when the loop file names one
        (``[plant] time_modbus``/``time_node``; the service's loops compare it with their
        speed, :class:`~apc_gateway.runtime.speed_check.SpeedCheck`).
        """
        modbus = config.plant.protocol == "modbus"

        def has(reg: object, node: object) -> bool:
            return (reg if modbus else node) is not None

        return cls(
            outputs=tuple(o.name for o in config.outputs),
            inputs=tuple(i.name for i in config.inputs),
            setpoints={
                o.name: setpoint_signal(o.name)
                for o in config.outputs
                if has(o.setpoint_modbus, o.setpoint_node)
            },
            applied={
                i.name: applied_signal(i.name)
                for i in config.inputs
                if has(i.applied_modbus, i.applied_node)
            },
            mode=MODE if has(config.mode.modbus, config.mode.node) else None,
            heartbeat=(
                HEARTBEAT
                if config.heartbeat is not None
                and has(config.heartbeat.modbus, config.heartbeat.node)
                else None
            ),
            ack=(
                ACK if config.ack is not None and has(config.ack.modbus, config.ack.node) else None
            ),
            limits={
                (o.name, which): limit_signal(o.name, which)
                for o in config.outputs
                for which, reg, node in (
                    ("lo", o.low_limit_modbus, o.low_limit_node),
                    ("hi", o.high_limit_modbus, o.high_limit_node),
                )
                if has(reg, node)
            },
            plant_time=(
                PLANT_TIME
                if plant_time
                and (config.plant.time_modbus if modbus else config.plant.time_node) is not None
                else None
            ),
        )

    @property
    def reads(self) -> tuple[str, ...]:
        """Every signal read each cycle."""
        extra = [s for s in (self.mode, self.ack, self.plant_time) if s]
        return (
            *self.outputs,
            *self.setpoints.values(),
            *self.limits.values(),
            *self.inputs,
            *self.applied.values(),
            *extra,
        )

    @property
    def writes(self) -> tuple[str, ...]:
        """Every signal the loop may write."""
        extra = [s for s in (self.mode, self.heartbeat, self.ack) if s]
        return (*self.inputs, *self.setpoints.values(), *self.limits.values(), *extra)
