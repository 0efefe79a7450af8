"""Checks for the fields of the frozen config dataclasses that every process shares."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


class RunCannotGoOn(RuntimeError):
    """The run's own settings or code stop it wherever it runs, so a restart would end alike:
    Diverged, or a learner that failed (module_agent.controller.LearnerFailed)."""


class Diverged(RunCannotGoOn):
    """The physics or a module's oscillators reached NaN or infinity: the run cannot go on
    (world_sim.world.SimulationDiverged, module_agent.controller.OscillatorsDiverged)."""


def require(config: object, names: tuple[str, ...], test: Callable[[float], bool], rule: str) -> None:
    """ValueError naming the first field of ``names`` whose value is no finite number (one
    read back from JSON may be anything) or fails ``test``, e.g. ``window_s must be > 0, got -2``."""
    for name in names:
        value = getattr(config, name)
        if not finite_number(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
        if not test(value):
            raise ValueError(f"{name} must be {rule}, got {value}")


def positive(value: float) -> bool:
    return value > 0


def non_negative(value: float) -> bool:
    return value >= 0


def finite_number(value) -> bool:
    """Whether a value read back from JSON is a finite int or float (not a bool) that a float
    can hold (JSON's integers have any number of digits)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def count(value) -> bool:
    """Whether a value read back from JSON is an int >= 0 (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def require_count(name: str, value, below: int | None = None) -> int:
    """``value``, read back from JSON (it may be anything), if it is an integer >= 0 (and
    < ``below``, if given); else ValueError naming ``name``."""
    if not count(value):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    if below is not None and value >= below:
        raise ValueError(f"{name} must be below {below}, got {value}")
    return value


def missing_keys(data: object, keys: tuple[str, ...]) -> list[str]:
    """The ``keys`` that a JSON document read from a file lacks (all of them if it is no object)."""
    return [key for key in keys if not (isinstance(data, dict) and key in data)]


def number_argument(parse, accepts: Callable[[float], bool], what: str):
    """An argparse type: ``parse(text)`` (int or float), finite, that ``accepts``; errors say it
    must be ``what``."""

    def convert(text: str):
        try:
            value = parse(text)
        except ValueError:
            value = None
        if value is None or not ((isinstance(value, int) or math.isfinite(value)) and accepts(value)):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return convert


positive_number = number_argument(float, positive, "a number > 0")
"""argparse type of an option that takes a number > 0 (a time, a gain)."""
