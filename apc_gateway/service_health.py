"""Service health: systemd readiness, watchdog and status, and a health file for containers.

Two small pieces, no asyncio in either:

- :class:`SdNotifier`, an ``sd_notify(3)`` client written by hand: one ``AF_UNIX``
  datagram per message to ``$NOTIFY_SOCKET`` (a path, or ``@name`` in the abstract
  namespace). Without ``NOTIFY_SOCKET`` it does nothing. A failed send is logged once (and
  once more when sends work again), never raised: the control loop must not notice.
- :class:`ServiceHealth`, fed with ``on_cycle(loop_name, status)`` after every cycle of
  every loop of the process (the hook of :func:`apc_gateway.app.run_service`):

  ``READY=1``
      once, when every loop has had its first good cycle (communication with its PLC and
      all measurements good);
  ``WATCHDOG=1``
      from the control loops' own callbacks and only while the process is *healthy*: every
      loop has completed an on-time cycle with its PLC (read answered, cycle finished
      before its next deadline) within the last ``window_s`` (half the systemd watchdog
      interval). At most one per ``window_s``: about two per watchdog interval. A stalled
      loop, a loop whose PLC has stopped answering and an event loop that no longer runs
      all stop the watchdog;
  ``STATUS=``
      each loop's mode and, while it is not in good health, its last error; sent only on a
      change and at most once per ``status_interval_s``;
  ``STOPPING=1``
      from :meth:`ServiceHealth.stopping`, before the loops shut down.

  The same *healthy* condition updates the modification time of a health file (at most
  once per ``touch_interval_s``), which ``apc-gateway health --file F --max-age S``
  checks: the container ``HEALTHCHECK``. :func:`check_health_file` is that check.

The window is half of ``WATCHDOG_USEC`` when systemd sets it; otherwise (a container) it
is three wall periods of the slowest loop, at least one second
(:meth:`ServiceHealth.from_environment`).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import stat
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from apc_gateway.runtime.loop import LoopStatus

__all__ = [
    "HealthReport",
    "SdNotifier",
    "ServiceHealth",
    "check_health_file",
    "watchdog_interval",
]

_log = logging.getLogger(__name__)

_MAX_ERROR_CHARS = 160
_MAX_STATUS_CHARS = 2000


class SdNotifier:
    """A minimal ``sd_notify(3)`` client: one datagram per message, never blocking.

    Parameters
    ----------
    address : str, optional
        The value of ``NOTIFY_SOCKET``: an absolute socket path, or ``@name`` for a socket
        in the abstract namespace. ``None`` or ``""``: every :meth:`notify` is a no-op.

    Notes
    -----
    The socket is non-blocking: when the receiver's queue is full the message is dropped
    (and logged) instead of stalling the control loop. ``vsock:`` addresses (systemd in a
    VM) are not supported: they are logged once and ignored.
    """

    def __init__(self, address: str | None) -> None:
        self.address = address or None
        self._target: str | None = None
        self._sock: socket.socket | None = None
        self._failing = False
        if self.address is None:
            return
        if self.address.startswith("@"):
            self._target = "\0" + self.address[1:]  # Linux abstract namespace
        elif self.address.startswith("/"):
            self._target = self.address
        else:
            _log.error(
                "NOTIFY_SOCKET=%r is neither an absolute path nor @abstract: "
                "systemd notifications are disabled",
                self.address,
            )

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> SdNotifier:
        """The notifier of ``$NOTIFY_SOCKET`` (a no-op one when it is unset)."""
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET"))

    @property
    def enabled(self) -> bool:
        """Whether messages go anywhere."""
        return self._target is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``VAR=value`` assignments in one datagram; ``True`` when it was sent.

        Parameters
        ----------
        *assignments : str
            E.g. ``"READY=1"``, ``"STATUS=..."``. A value must not contain a newline (the
            separator of the protocol): newlines are replaced by spaces.

        Returns
        -------
        bool
            ``False`` when disabled or when the send failed (logged, never raised).
        """
        if self._target is None or not assignments:
            return False
        payload = "\n".join(a.replace("\n", " ") for a in assignments).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # not inherited
                self._sock.setblocking(False)
            self._sock.sendto(payload, self._target)
        except OSError as exc:
            if not self._failing:
                self._failing = True
                _log.error(
                    "cannot notify systemd at %s: %s (further failures at DEBUG)",
                    self.address,
                    exc,
                )
            else:
                _log.debug("cannot notify systemd at %s: %s (still)", self.address, exc)
            return False
        if self._failing:
            self._failing = False
            _log.info("systemd notifications to %s work again", self.address)
        return True

    def close(self) -> None:
        """Close the socket (a later :meth:`notify` opens a new one)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval(environ: Mapping[str, str] | None = None) -> float | None:
    """The systemd watchdog interval in seconds, from ``WATCHDOG_USEC``, or ``None``.

    ``None`` also when ``WATCHDOG_PID`` names another process (the watchdog is not ours)
    or the value is not a positive integer (logged).
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        value = 0
    if value <= 0:
        _log.error("WATCHDOG_USEC=%r is not a positive integer: watchdog disabled", usec)
        return None
    return value / 1e6


@dataclass
class _LoopHealth:
    good_seen: bool = False  # a first good cycle (comm and measurements) happened
    last_ok: float = -math.inf  # clock time of the last on-time cycle with the PLC
    summary: str = ""


class ServiceHealth:
    """Readiness, watchdog, status line and health file of one gateway process.

    Parameters
    ----------
    loops : sequence of str
        Names of every loop of the process; the process is ready and healthy only when all
        of them are.
    window_s : float
        A loop counts as live while its last on-time cycle with the PLC is at most this
        old (s). With a systemd watchdog: half its interval.
    notifier : SdNotifier, optional
        Where ``READY``/``WATCHDOG``/``STATUS``/``STOPPING`` go (none: nothing is sent).
    watchdog : bool
        Send ``WATCHDOG=1`` (systemd asked for it with ``WATCHDOG_USEC``).
    health_file : Path, optional
        Touched while healthy (container health checks).
    clock : callable
        Monotonic seconds (injectable for tests).
    status_interval_s : float
        Smallest interval between two ``STATUS=`` messages (s).
    touch_interval_s : float, optional
        Smallest interval between two updates of the health file (s); default
        ``min(1, window_s / 2)``.
    """

    def __init__(
        self,
        loops: Sequence[str],
        *,
        window_s: float,
        notifier: SdNotifier | None = None,
        watchdog: bool = False,
        health_file: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        status_interval_s: float = 1.0,
        touch_interval_s: float | None = None,
    ) -> None:
        if not loops:
            raise ValueError("ServiceHealth needs at least one loop")
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s must be > 0, got {window_s!r}")
        self.window_s = float(window_s)
        self.notifier = notifier or SdNotifier(None)
        self.watchdog = bool(watchdog) and self.notifier.enabled
        self.health_file = health_file
        self.clock = clock
        self.status_interval_s = float(status_interval_s)
        self.touch_interval_s = (
            min(1.0, self.window_s / 2) if touch_interval_s is None else float(touch_interval_s)
        )
        self._loops = {name: _LoopHealth(summary=f"{name} starting") for name in loops}
        self.ready = False
        self.stopped = False
        self.healthy = False
        self._next_watchdog = -math.inf
        self._next_touch = -math.inf
        self._next_check = -math.inf
        self._next_status = -math.inf
        self._status_dirty = True
        self._sent_status = ""
        self._touch_failing = False
        self._callback_failing = False

    @classmethod
    def from_environment(
        cls,
        wall_periods: Mapping[str, float],
        *,
        health_file: Path | None = None,
        environ: Mapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> ServiceHealth:
        """Health of the loops ``wall_periods`` (name -> wall period, s) as systemd asks.

        The notifier comes from ``NOTIFY_SOCKET``, the watchdog from ``WATCHDOG_USEC``
        (window: half its interval); without a watchdog the window is three wall periods
        of the slowest loop, at least 1 s. A watchdog interval shorter than four wall
        periods of the slowest loop is logged as a warning: the watchdog would fire.
        """
        notifier = SdNotifier.from_environment(environ)
        interval = watchdog_interval(environ) if notifier.enabled else None
        slowest = max(wall_periods.values())
        if interval is None:
            window = max(1.0, 3.0 * slowest)
        else:
            window = interval / 2
            if interval < 4 * slowest:
                _log.warning(
                    "the systemd watchdog interval (%.3g s) is shorter than 4 wall periods of "
                    "the slowest loop (%.3g s): raise WatchdogSec= or the watchdog will fire",
                    interval,
                    slowest,
                )
        return cls(
            list(wall_periods),
            window_s=window,
            notifier=notifier,
            watchdog=interval is not None,
            health_file=health_file,
            clock=clock,
        )

    @property
    def active(self) -> bool:
        """Whether there is anything to do (a notifier or a health file)."""
        return self.notifier.enabled or self.health_file is not None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Before the loops start: remove a stale health file, announce the start."""
        self._remove_health_file()
        self._send_status(self.clock(), force=True)

    def stopping(self) -> None:
        """Send ``STOPPING=1`` (once) and remove the health file; no watchdog after it."""
        if self.stopped:
            return
        self.stopped = True
        self.healthy = False
        self.notifier.notify("STOPPING=1", "STATUS=stopping")
        self._remove_health_file()

    def close(self) -> None:
        """Release the notification socket."""
        self.notifier.close()

    # ------------------------------------------------------------------ the hook
    def on_cycle(self, name: str, status: LoopStatus) -> None:
        """Account for one finished cycle of loop ``name``; never raises.

        Called from the control loop after every cycle (the ``on_cycle`` hook of
        :func:`apc_gateway.app.run_service`).
        """
        try:
            self._on_cycle(name, status)
        except Exception:
            if not self._callback_failing:
                self._callback_failing = True
                _log.exception("service health: unexpected error (logged once)")

    def _on_cycle(self, name: str, status: LoopStatus) -> None:
        if self.stopped:
            return
        now = self.clock()
        loop = self._loops.get(name)
        if loop is None:  # a loop we were not told about: take it in
            loop = self._loops[name] = _LoopHealth()
        good = status.comm_ok and status.inputs_good
        if good:
            loop.good_seen = True
        if status.comm_ok and status.last_cycle_on_time:
            loop.last_ok = now
        summary = _summary(name, status, good)
        if summary != loop.summary:
            loop.summary = summary
            self._status_dirty = True
        if not self.ready and good and all(h.good_seen for h in self._loops.values()):
            self.ready = True
            _log.info("all %d loop(s) had a good cycle: ready", len(self._loops))
            self.notifier.notify("READY=1", f"STATUS={self._status_text()}")
            self._status_dirty = False
            self._sent_status = self._status_text()
            self._next_status = now + self.status_interval_s
        if now >= self._next_check:
            self._check(now)
        if self._status_dirty and now >= self._next_status:
            self._send_status(now)

    # ------------------------------------------------------------------ pieces
    def _check(self, now: float) -> None:
        """Evaluate health; feed the watchdog and the health file when due."""
        late = [n for n, h in self._loops.items() if now - h.last_ok > self.window_s]
        healthy = self.ready and not late
        if healthy != self.healthy:
            if healthy:
                _log.info("healthy: every loop completes on-time cycles with its PLC")
            elif self.ready:
                _log.warning(
                    "not healthy: no on-time cycle with the PLC for more than %.3g s: %s%s",
                    self.window_s,
                    ", ".join(late),
                    " (watchdog withheld)" if self.watchdog else "",
                )
            self.healthy = healthy
        if not healthy:
            self._next_check = -math.inf  # look again at the next cycle
            return
        if self.watchdog and now >= self._next_watchdog:
            self.notifier.notify("WATCHDOG=1")
            self._next_watchdog = now + self.window_s
        if self.health_file is not None and now >= self._next_touch:
            self._touch()
            self._next_touch = now + self.touch_interval_s
        nxt = [now + self.window_s / 2]  # at least that often, for the log
        if self.health_file is not None:
            nxt.append(self._next_touch)
        if self.watchdog:
            nxt.append(self._next_watchdog)
        self._next_check = min(nxt)

    def _status_text(self) -> str:
        text = "; ".join(h.summary for h in self._loops.values())
        if len(text) > _MAX_STATUS_CHARS:
            text = text[: _MAX_STATUS_CHARS - 3] + "..."
        return text

    def _send_status(self, now: float, *, force: bool = False) -> None:
        text = self._status_text()
        self._status_dirty = False
        if text == self._sent_status and not force:
            return
        self._sent_status = text
        self._next_status = now + self.status_interval_s
        self.notifier.notify(f"STATUS={text}")

    def _touch(self) -> None:
        assert self.health_file is not None
        try:
            try:
                os.utime(self.health_file)
            except FileNotFoundError:
                fd = os.open(self.health_file, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)
                os.close(fd)
        except OSError as exc:
            if not self._touch_failing:
                self._touch_failing = True
                _log.error("cannot update the health file %s: %s", self.health_file, exc)
            return
        if self._touch_failing:
            self._touch_failing = False
            _log.info("the health file %s is updated again", self.health_file)

    def _remove_health_file(self) -> None:
        if self.health_file is None:
            return
        try:
            self.health_file.unlink(missing_ok=True)
        except OSError as exc:
            _log.error("cannot remove the health file %s: %s", self.health_file, exc)


def _summary(name: str, status: LoopStatus, good: bool) -> str:
    mode = getattr(status.mode, "name", str(status.mode))
    if good:
        return f"{name} {mode} ok"
    error = " ".join((status.last_error or "no good data yet").split())
    if len(error) > _MAX_ERROR_CHARS:
        error = error[: _MAX_ERROR_CHARS - 3] + "..."
    return f"{name} {mode}: {error}"


@dataclass(frozen=True)
class HealthReport:
    """The answer of :func:`check_health_file`.

    Attributes
    ----------
    ok : bool
        The file exists and is at most ``max_age`` seconds old.
    message : str
        One line for the operator (the reason when not ``ok``).
    """

    ok: bool
    message: str


def check_health_file(path: Path, max_age_s: float, *, now: float | None = None) -> HealthReport:
    """Whether a running gateway has been healthy within the last ``max_age_s`` seconds.

    Parameters
    ----------
    path : Path
        The ``--health-file`` of ``apc-gateway run``.
    max_age_s : float
        Largest accepted age of the file's modification time (s).
    now : float, optional
        Unix time to compare with (default: now).

    Returns
    -------
    HealthReport
        Never raises for a missing or unreadable file: that is an unhealthy report.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return HealthReport(
            False,
            f"unhealthy: {path} does not exist (the gateway is not running or has not been "
            "healthy since it started)",
        )
    except OSError as exc:
        return HealthReport(False, f"unhealthy: cannot read {path}: {exc.strerror or exc}")
    if not stat.S_ISREG(st.st_mode):
        return HealthReport(False, f"unhealthy: {path} is not a regular file")
    age = (time.time() if now is None else now) - st.st_mtime
    if age > max_age_s:
        return HealthReport(
            False,
            f"unhealthy: {path} last updated {age:.1f} s ago (max {max_age_s:g} s): "
            "a loop is stalled or cannot reach its PLC",
        )
    return HealthReport(True, f"healthy: {path} updated {max(age, 0.0):.1f} s ago")
