"""Argument types and the parser class shared by the command-line modules.

A bad argument raises :class:`UsageError` (a ``ValueError``): the command line prints its
one-line message and exits 2, no traceback.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = [
    "Parser",
    "UsageError",
    "int_at_least",
    "non_negative_int",
    "positive_float",
    "positive_int",
]


class UsageError(ValueError):
    """A command-line argument is wrong (exit code 2)."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise :class:`UsageError` instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        """Raise the message as a :class:`UsageError` (argparse would exit 2 itself)."""
        raise UsageError(f"{self.prog}: {message}")


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: a whole number ``>= minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


positive_int = int_at_least(1)
"""A whole number >= 1."""
non_negative_int = int_at_least(0)
"""A whole number >= 0."""


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value
