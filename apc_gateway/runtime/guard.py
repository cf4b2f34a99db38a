"""Which exceptions may end a loop's task, and which are faults to survive.

Python 3.11's ``asyncio.timeout`` turns only the exact :class:`asyncio.CancelledError`
into :class:`TimeoutError`; a library that raises a *subclass* of it (asyncua's
``CancelledWithResultError`` when a reply races a timeout) would otherwise look like a
shutdown. A cancellation is genuine only when the running task has a pending cancel
request (``Task.cancelling() > 0``).
"""

from __future__ import annotations

import asyncio

__all__ = ["ends_task"]


def ends_task(exc: BaseException) -> bool:
    """Whether ``exc`` must propagate: interpreter exit or a cancellation this task was asked for.

    Parameters
    ----------
    exc : BaseException
        Raised by an adapter, a callback or the loop's own code.

    Returns
    -------
    bool
        True for :class:`KeyboardInterrupt`, :class:`SystemExit` and a
        :class:`asyncio.CancelledError` while the current task is being cancelled; False
        for everything else (plain errors, other ``BaseException`` subclasses, stray
        cancellations), which the loop must treat as a fault and survive.
    """
    if isinstance(exc, KeyboardInterrupt | SystemExit):
        return True
    if isinstance(exc, asyncio.CancelledError):
        task = asyncio.current_task()
        return task is None or task.cancelling() > 0
    return False
