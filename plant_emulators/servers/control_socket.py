"""Local control socket: line-delimited JSON over TCP, for fault injection at run time.

Each request is one JSON object on one line; each answer is one JSON object on one line,
``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. The connection stays open
for further requests. Commands (one per request object):

=======================================  =================================================
``{"fault": "nan:y1"}``                  inject a fault (or a list of specs), see `faults`
``{"clear": "all"}``                     clear faults: ``all``, a kind, a signal, a spec
``{"set_flow_ratios": {"g1": 0.6}}``     move the tank's valves (g1 and/or g2)
``{"write": {"v1": 3.0}}``               write signals, validated like a protocol write
``{"alarm_reset": true}``                clear the latched alarm
``{"drop": true}``                       close every client connection (= ``drop`` fault)
``{"status": true}``                     plant, time, faults, heartbeat and all values
=======================================  =================================================

Answers to ``fault``, ``clear`` and ``set_flow_ratios`` carry the active faults
(``"faults": [...]``); ``status`` answers ``{"ok": true, "status": {...}}``. There is no
authentication: bind it to a loopback address.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
from typing import Any

from .plant_runner import PlantRunner

__all__ = ["ControlCommandError", "ControlServer", "handle_command"]

_log = logging.getLogger(__name__)

_MAX_LINE = 64 * 1024


class ControlCommandError(ValueError):
    """A control request is malformed or names an unknown command."""


def handle_command(runner: PlantRunner, request: object) -> dict[str, Any]:
    """Execute one decoded control request and return the answer object.

    Parameters
    ----------
    runner : PlantRunner
    request : object
        The decoded JSON value; must be an object with exactly one command key.

    Returns
    -------
    dict
        ``{"ok": True, ...}``.

    Raises
    ------
    ValueError
        Malformed request or refused command (`ControlCommandError`,
        `faults.FaultSpecError`, `signal_map.SignalError`, ...).
    """
    if not isinstance(request, dict) or len(request) != 1:
        raise ControlCommandError("a request is a JSON object with exactly one command key")
    ((cmd, arg),) = request.items()
    if cmd == "fault":
        specs = arg if isinstance(arg, list) else [arg]
        if not all(isinstance(s, str) for s in specs):
            raise ControlCommandError('"fault" takes a spec string or a list of them')
        for spec in specs:
            runner.inject(spec)
        return {"ok": True, "faults": [f.spec for f in runner.faults()]}
    if cmd == "clear":
        cleared = runner.clear(arg)
        return {
            "ok": True,
            "cleared": [f.spec for f in cleared],
            "faults": [f.spec for f in runner.faults()],
        }
    if cmd == "set_flow_ratios":
        if not isinstance(arg, dict) or not arg or set(arg) - {"g1", "g2"}:
            raise ControlCommandError('"set_flow_ratios" takes {"g1": x, "g2": y} (either or both)')
        runner.set_flow_ratios(arg.get("g1"), arg.get("g2"))
        return {"ok": True, "faults": [f.spec for f in runner.faults()]}
    if cmd == "write":
        if not isinstance(arg, dict) or not arg:
            raise ControlCommandError('"write" takes {"signal": value, ...}')
        return {"ok": True, "written": runner.write_many(arg)}
    if cmd == "alarm_reset":
        runner.alarm_reset()
        return {"ok": True}
    if cmd == "drop":
        runner.drop_connections()
        return {"ok": True}
    if cmd == "status":
        return {"ok": True, "status": runner.status()}
    raise ControlCommandError(
        f"unknown command {cmd!r} (commands: fault, clear, set_flow_ratios, write, "
        "alarm_reset, drop, status)"
    )


class ControlServer:
    """The control socket of an emulator.

    Parameters
    ----------
    runner : PlantRunner
    host : str
        Address to bind; a non-loopback address is allowed but logged as a warning.
    port : int
        TCP port; 0 picks a free one (see `address`).
    """

    def __init__(self, runner: PlantRunner, host: str, port: int) -> None:
        self.runner = runner
        self.host = host
        self.port = port
        self._server: asyncio.Server | None = None
        self._clients: set[asyncio.StreamWriter] = set()

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        if self._server is not None and self._server.sockets:
            host, port = self._server.sockets[0].getsockname()[:2]
            return host, port
        return self.host, self.port

    async def start(self) -> None:
        """Start listening.

        Raises
        ------
        OSError
            The address cannot be bound.
        """
        try:
            if not ipaddress.ip_address(self.host).is_loopback:
                _log.warning(
                    "control socket on non-loopback %s: anyone there can inject faults", self.host
                )
        except ValueError:
            if self.host != "localhost":
                _log.warning("control socket on %s: make sure it is a loopback address", self.host)
        try:
            self._server = await asyncio.start_server(
                self._serve, self.host, self.port, limit=_MAX_LINE
            )
        except OSError as exc:
            raise OSError(
                f"control socket: cannot listen on {self.host}:{self.port}: {exc}"
            ) from exc
        _log.info("control socket on %s:%d", *self.address)

    async def stop(self) -> None:
        """Close the listener and every control connection."""
        if self._server is None:
            return
        server, self._server = self._server, None
        server.close()
        for w in list(self._clients):
            w.close()
        await server.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, asyncio.LimitOverrunError):
                    await self._send(writer, {"ok": False, "error": "request line too long"})
                    break
                except ConnectionError:
                    break
                if not line:
                    break
                if not line.strip():
                    continue
                await self._send(writer, self._answer(line))
        finally:
            self._clients.discard(writer)
            writer.close()

    def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            request = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return {"ok": False, "error": f"invalid JSON: {exc}"}
        try:
            answer = handle_command(self.runner, request)
        except (ValueError, TypeError) as exc:
            _log.info("control request %s refused: %s", line.strip()[:200], exc)
            return {"ok": False, "error": str(exc)}
        _log.debug("control request %s done", line.strip()[:200])
        return answer

    @staticmethod
    async def _send(writer: asyncio.StreamWriter, obj: dict[str, Any]) -> None:
        try:
            data = json.dumps(obj, allow_nan=False, default=str)
        except ValueError as exc:
            data = json.dumps({"ok": False, "error": f"answer not serialisable: {exc}"})
        try:
            writer.write(data.encode() + b"\n")
            await writer.drain()
        except ConnectionError:
            pass
