"""Benchmarks (commands that print figures, never tests)."""

__all__: list[str] = []
