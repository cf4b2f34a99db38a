"""Server-side login sessions with CSRF tokens, and a throttle for failed logins.

A session is a random 256-bit id in an ``HttpOnly``, ``SameSite=Strict`` cookie (``Secure``
over HTTPS) that names an entry held in memory: the user, a CSRF token, when it was created
and last used. Logging out or restarting the HMI ends it; it expires after
``idle_s`` without a request and after ``max_age_s`` in any case. Every state-changing
request (POST) must carry the session's CSRF token (``X-CSRF-Token`` header, or the form
field ``csrf`` of the login and logout forms), compared in constant time.

Before login there is no session: the login form carries a *pre-session* token that
must equal the one in its own short-lived cookie (double submit), so that another site
cannot log a browser in under its own account.
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

__all__ = [
    "LOGIN_COOKIE",
    "SESSION_COOKIE",
    "LoginThrottle",
    "Session",
    "SessionStore",
    "same_token",
]

SESSION_COOKIE: Final = "apc_hmi_session"
"""Name of the session cookie."""

LOGIN_COOKIE: Final = "apc_hmi_login"
"""Name of the pre-session cookie of the login form."""


def same_token(a: str | None, b: str | None) -> bool:
    """Constant-time comparison of two tokens (False if either is missing)."""
    if not a or not b:
        return False
    return hmac.compare_digest(a.encode(), b.encode())


@dataclass
class Session:
    """One logged-in browser.

    Attributes
    ----------
    id : str
        The cookie's value.
    user : str
    csrf : str
        The token every POST must carry.
    created, last_seen : float
        Monotonic seconds.
    peer : str
        The client address at login (for the audit trail).
    """

    id: str
    user: str
    csrf: str
    created: float
    last_seen: float
    peer: str = ""
    closed: bool = field(default=False)


class SessionStore:
    """The sessions of one HMI process (thread-safe).

    Parameters
    ----------
    idle_s : float
        A session ends after this long without a request (default 8 h: a shift).
    max_age_s : float
        ... and after this long in any case (default 12 h).
    clock : callable
        Monotonic seconds (injected in tests).
    """

    def __init__(
        self,
        *,
        idle_s: float = 8 * 3600.0,
        max_age_s: float = 12 * 3600.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.idle_s = idle_s
        self.max_age_s = max_age_s
        self._clock = clock
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}

    def create(self, user: str, peer: str = "") -> Session:
        """A new session for `user`."""
        now = self._clock()
        session = Session(
            secrets.token_urlsafe(32), user, secrets.token_urlsafe(32), now, now, peer
        )
        with self._lock:
            self._expire(now)
            self._sessions[session.id] = session
        return session

    def get(self, sid: str | None, *, touch: bool = True) -> Session | None:
        """The live session with id `sid` (refreshes its idle timer), or ``None``."""
        if not sid:
            return None
        now = self._clock()
        with self._lock:
            session = self._sessions.get(sid)
            if session is None:
                return None
            if self._dead(session, now):
                self._drop(session)
                return None
            if touch:
                session.last_seen = now
            return session

    def alive(self, session: Session) -> bool:
        """Whether `session` is still valid (not logged out, not expired)."""
        with self._lock:
            if session.closed or self._sessions.get(session.id) is not session:
                return False
            if self._dead(session, self._clock()):
                self._drop(session)
                return False
            return True

    def end(self, sid: str | None) -> Session | None:
        """Log out: remove the session (returns it, or ``None``)."""
        with self._lock:
            session = self._sessions.get(sid or "")
            if session is not None:
                self._drop(session)
            return session

    def end_user(self, user: str) -> int:
        """End every session of `user` (removed from the users file); how many."""
        with self._lock:
            doomed = [s for s in self._sessions.values() if s.user == user]
            for session in doomed:
                self._drop(session)
            return len(doomed)

    def __len__(self) -> int:
        with self._lock:
            self._expire(self._clock())
            return len(self._sessions)

    def _dead(self, session: Session, now: float) -> bool:
        return (
            session.closed
            or now - session.last_seen > self.idle_s
            or now - session.created > self.max_age_s
        )

    def _drop(self, session: Session) -> None:
        session.closed = True
        self._sessions.pop(session.id, None)

    def _expire(self, now: float) -> None:
        for session in [s for s in self._sessions.values() if self._dead(s, now)]:
            self._drop(session)


class LoginThrottle:
    """Failed logins per user name and per client address: a lock-out that doubles.

    After `free` failures in a row for a name (or from an address), each further attempt
    must wait ``base_s * 2**(failures - free)`` seconds (at most `max_s`) after the last
    failure; a success clears the name's count (not the address's: logging in to one's
    own account must not reset the lock-out of an address that guesses other users'
    passwords). Failures are forgotten `forget_s` after the last one.

    Parameters
    ----------
    free : int
    base_s, max_s, forget_s : float
    clock : callable
    """

    def __init__(
        self,
        *,
        free: int = 5,
        base_s: float = 2.0,
        max_s: float = 300.0,
        forget_s: float = 3600.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.free, self.base_s, self.max_s, self.forget_s = free, base_s, max_s, forget_s
        self._clock = clock
        self._lock = threading.Lock()
        self._fails: dict[str, tuple[int, float]] = {}

    def _wait_locked(self, keys: tuple[str, ...], now: float) -> float:
        worst = 0.0
        for key in keys:
            count, last = self._fails.get(key, (0, 0.0))
            if count >= self.free and now - last <= self.forget_s:
                # the exponent is capped: 2.0 ** 1100 would overflow after days of attempts
                delay = min(self.max_s, self.base_s * 2.0 ** min(count - self.free, 64))
                worst = max(worst, last + delay - now)
        return max(0.0, worst)

    def wait_s(self, *keys: str) -> float:
        """Seconds before another attempt for these keys is allowed (0: now)."""
        with self._lock:
            return self._wait_locked(keys, self._clock())

    def begin(self, *keys: str) -> float:
        """Start an attempt: the wait (> 0: refused, nothing counted), or 0 and counted.

        The attempt is counted as a failure *before* the password is checked, in the same
        lock as the check of the wait: parallel requests cannot all pass the check while
        the first ones are still being verified. :meth:`succeeded` takes it back.
        """
        now = self._clock()
        with self._lock:
            wait = self._wait_locked(keys, now)
            if wait > 0:
                return wait
            self._count_locked(keys, now)
            return 0.0

    def _count_locked(self, keys: tuple[str, ...], now: float) -> None:
        if len(self._fails) > 10_000:  # a flood of names: forget the oldest half
            for key in sorted(self._fails, key=lambda k: self._fails[k][1])[:5000]:
                del self._fails[key]
        for key in keys:
            count, last = self._fails.get(key, (0, 0.0))
            self._fails[key] = (count + 1 if now - last <= self.forget_s else 1, now)

    def still_failed(self, *keys: str) -> None:
        """An attempt :meth:`begin` counted has failed: its lock-out starts now."""
        now = self._clock()
        with self._lock:
            for key in keys:
                if key in self._fails:
                    self._fails[key] = (self._fails[key][0], now)

    def failed(self, *keys: str) -> None:
        """Count a failed attempt for each key."""
        with self._lock:
            self._count_locked(keys, self._clock())

    def succeeded(self, *keys: str, begun: tuple[str, ...] = ()) -> None:
        """Clear the counts of `keys`; take back the attempt :meth:`begin` counted for `begun`.

        Only the user name's count is cleared by a login: an address's failures stay, so
        that logging in to one's own account does not reset the lock-out of an address
        that guesses other users' passwords.
        """
        with self._lock:
            for key in keys:
                self._fails.pop(key, None)
            for key in begun:
                if key in keys or key not in self._fails:
                    continue
                count, last = self._fails[key]
                if count <= 1:
                    del self._fails[key]
                else:
                    self._fails[key] = (count - 1, last)
