"""Applying the operator commands a loop accepted since its last cycle, oldest first.

Each command goes through the same rules as its PLC-register path (the mode machine,
the setpoint and limit checks, the measurement latches) and is reported back to its
sender as ``command_applied`` or ``command_not_applied``
(:class:`~apc_gateway.runtime.commands.CommandInbox`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .audit import command_who
from .commands import AckCommand, LimitsCommand, ModeCommand, SetpointCommand

if TYPE_CHECKING:
    from .loop import ControlLoop

__all__ = ["apply_commands"]


def apply_commands(loop: ControlLoop) -> None:
    """Apply the commands ``loop`` accepted since its last cycle, oldest first."""
    assert loop.commands is not None
    for accepted in loop.commands.drain():
        cmd = accepted.command
        if isinstance(cmd, ModeCommand):  # the PLC mode register's path
            changed, reason = loop.modes.request(cmd.mode, inputs_good=loop.status.inputs_good)
            if changed:
                loop.set_mode(
                    cmd.mode,
                    "operator request (command)",
                    who=command_who(cmd.by, accepted.source or None),
                )
                loop.mode_register.assert_next = True  # show it in the PLC's register
                loop.commands.applied(accepted, f"mode is {cmd.mode.name}")
            elif cmd.mode == loop.status.mode:
                loop.commands.applied(accepted, reason)
            else:
                loop.commands.not_applied(accepted, reason)
        elif isinstance(cmd, SetpointCommand):
            text = loop.setpoints.command(
                cmd.index, cmd.value, who=command_who(cmd.by, accepted.source or None)
            )
            loop.publish_setpoints()
            loop.commands.applied(accepted, f"{text} (until its PLC register changes)")
        elif isinstance(cmd, LimitsCommand):
            ok, text = loop.limits.request(cmd.index, cmd.low, cmd.high, "command")
            if ok:
                loop.publish_setpoints()
                loop.commands.applied(accepted, text)
            else:
                loop.commands.not_applied(accepted, text)
        elif isinstance(cmd, AckCommand):
            released = loop.acknowledge(
                cmd.output,
                "command",
                who=command_who(cmd.by, accepted.source or None),
                rid=cmd.id,
            )
            loop.commands.applied(accepted, f"released: {', '.join(released) or 'none'}")
        elif loop.controller is None:
            loop.commands.not_applied(
                accepted, "no controller yet (it starts from the initial covariance)"
            )
        else:
            loop.controller.request_covariance_reset()
            loop.commands.applied(accepted, "covariance reset requested")
