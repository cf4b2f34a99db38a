"""The PLC's mode register: operator requests in, the gateway's mode out.

The register holds the code of the gateway's mode (``mode.codes``). A *change* written
by the HMI is a request, passed through :meth:`ModeMachine.request
<apc_gateway.runtime.modes.ModeMachine.request>`; when the gateway changes mode on its
own, or refuses a request, it writes its real mode back so the HMI always shows it.

A value found after a communication loss (the gateway could not see when it was
written) follows one documented rule, never silently:

* the same code the gateway last saw or wrote: nothing was requested; the gateway
  writes its mode back (a restarted PLC may have lost it);
* a request for a mode that gives the gateway *less* authority (MONITOR, MANUAL, HOLD)
  is honoured (an operator who took over during the loss keeps control);
* a request for AUTO (or TEST) is refused with an event: the operator confirms it by
  writing it again once the link is back;
* a value that is not a mode code is refused with an event and overwritten.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from apc_gateway.fieldbus.base import Quality, SignalValue

from .modes import Mode, ModeMachine

__all__ = ["ModeRegister"]

EventFn = Callable[[str, str, str, Mapping[str, Any]], None]


class ModeRegister:
    """State of one loop's mode register.

    Parameters
    ----------
    codes : mapping
        Mode -> register code.
    event : callable
        ``event(kind, severity, message, data)`` of the loop.
    """

    def __init__(self, codes: Mapping[Mode, int], event: EventFn) -> None:
        self.codes = dict(codes)
        self._modes = {v: k for k, v in self.codes.items()}
        self._event = event
        self.seen: int | None = None
        """Last code seen in or written to the register (None before the first write)."""
        self.assert_next = True
        """Write the gateway's mode at the next chance."""
        self.after_outage = False

    def link_lost(self) -> None:
        """Communication failed: the next value read follows the outage rule."""
        self.after_outage = True
        self.assert_next = True

    def observe(
        self, sample: SignalValue, machine: ModeMachine, *, inputs_good: bool
    ) -> tuple[Mode | None, str]:
        """Read the register of this cycle; return ``(new mode, reason)`` of a granted request.

        Parameters
        ----------
        sample : SignalValue
            The register as read.
        machine : ModeMachine
            The loop's mode rules (changed in place when a request is granted).
        inputs_good : bool
            Whether this cycle's measurements are good (AUTO and MANUAL need it).
        """
        value = sample.value
        code = int(value) if sample.quality is Quality.GOOD and math.isfinite(value) else None
        if code is not None and code != value:
            code = None
        if self.after_outage and self.seen is not None:
            self.after_outage = False
            self.assert_next = True
            if code == self.seen:
                return None, ""
            return self._after_outage(code, value, machine, inputs_good)
        self.after_outage = False
        if self.assert_next or self.seen is None:
            return None, ""  # the gateway's own mode goes into the register this cycle
        if code == self.seen:
            return None, ""
        requested = self._modes.get(code) if code is not None else None
        if requested is None:
            self._event(
                "mode_request_refused",
                "warning",
                f"mode register holds {value!r}, not a known mode code",
                {"value": value, "current": machine.mode.name, "who": "PLC register"},
            )
            self.assert_next = True
            return None, ""
        changed, reason = machine.request(requested, inputs_good=inputs_good)
        self.seen = code
        if changed:
            return requested, "operator request"
        if requested != machine.mode:
            self._event(
                "mode_request_refused",
                "warning",
                reason,
                {
                    "requested": requested.name,
                    "current": machine.mode.name,
                    "reason": reason,
                    "who": "PLC register",
                },
            )
            self.assert_next = True  # show the operator the mode the loop is really in
        return None, ""

    def _after_outage(
        self, code: int | None, value: float, machine: ModeMachine, inputs_good: bool
    ) -> tuple[Mode | None, str]:
        requested = self._modes.get(code) if code is not None else None
        if requested is None:
            self._event(
                "mode_request_refused",
                "warning",
                f"mode register holds {value!r} after the communication loss, not a known "
                f"mode code: {machine.mode.name} written back",
                {
                    "value": value,
                    "during_outage": True,
                    "current": machine.mode.name,
                    "who": "PLC register",
                },
            )
            return None, ""
        if requested in (Mode.AUTO, Mode.TEST) and machine.mode != requested:
            self._event(
                "mode_request_refused",
                "warning",
                f"{requested.name} was written during the communication loss: not taken; "
                f"write {requested.name} again now that the link is back (mode stays "
                f"{machine.mode.name})",
                {
                    "requested": requested.name,
                    "during_outage": True,
                    "current": machine.mode.name,
                    "who": "PLC register",
                },
            )
            return None, ""
        current = machine.mode.name
        changed, reason = machine.request(requested, inputs_good=inputs_good)
        if changed:
            self._event(
                "mode_request_honoured",
                "warning",
                f"{requested.name} was written during the communication loss: honoured",
                {
                    "requested": requested.name,
                    "during_outage": True,
                    "current": current,
                    "who": "PLC register",
                },
            )
            return requested, "operator request (written during the communication loss)"
        if requested != machine.mode:
            self._event(
                "mode_request_refused",
                "warning",
                f"{requested.name} written during the communication loss: {reason}",
                {
                    "requested": requested.name,
                    "during_outage": True,
                    "current": machine.mode.name,
                    "reason": reason,
                    "who": "PLC register",
                },
            )
        return None, ""

    def stage(self, writes: dict[str, float], signal: str | None, mode: Mode) -> None:
        """Add the gateway's mode to this cycle's writes when it must be asserted."""
        if self.assert_next and signal is not None:
            writes[signal] = float(self.codes[mode])
            self.seen = self.codes[mode]
            self.assert_next = False
