"""Checks for the fields of the frozen config dataclasses that every process shares."""

from __future__ import annotations

from collections.abc import Callable


def require(config: object, names: tuple[str, ...], test: Callable[[float], bool], rule: str) -> None:
    """ValueError naming the first field of ``names`` whose value fails ``test``,
    e.g. ``window_s must be > 0, got -2``."""
    for name in names:
        value = getattr(config, name)
        if not test(value):
            raise ValueError(f"{name} must be {rule}, got {value}")


def positive(value: float) -> bool:
    return value > 0


def non_negative(value: float) -> bool:
    return value >= 0
