"""The shared reward (paper §4): y = √(Δx² + Δy²) / T of the robot's centre of mass per window
(T the window's measured time: the window less its unmeasured start, RewardConfig.settle_s)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from bus.validate import finite_number, non_negative, positive, require


@dataclass(frozen=True)
class RewardConfig:
    """window_s: reward window T (s); 2.5 s is two periods of the oscillators' own 0.8 Hz,
    chosen so that the centre of mass's swing within a stride cancels out of the reward (the
    paper's 2 s is 1.6 periods). The coupled robot's clocks run at about 0.768 Hz, so it is
    1.92 of their periods; 2.6 s, two of them, learned no better (docs/tuning.md).
    settle_s: time at the start of each window that is not measured, so the gait can settle
    after a parameter switch (s)."""

    window_s: float = 2.5
    settle_s: float = 0.0

    def __post_init__(self) -> None:
        require(self, ("window_s",), positive, "> 0")
        require(self, ("settle_s",), non_negative, ">= 0")
        if not self.settle_s < self.window_s:
            raise ValueError(f"settle_s must be in [0, window_s = {self.window_s:g}), got {self.settle_s:g}")

    @property
    def measured_s(self) -> float:
        """The part of each window that the reward measures, after the settle (s)."""
        return self.window_s - self.settle_s


def ticks_in(seconds: float, control_period_s: float, name: str) -> int:
    """A duration as a whole number of control ticks; ValueError if it is not one."""
    ticks = round(seconds / control_period_s)
    if abs(ticks * control_period_s - seconds) > 1e-9 * max(1.0, seconds):
        raise ValueError(f"{name} must be a multiple of the control period {control_period_s} s, got {seconds}")
    return ticks


def window_ticks(config: RewardConfig, control_period_s: float) -> tuple[int, int]:
    """The window and its unmeasured start in control ticks; ValueError unless the window is
    at least one tick and the settle leaves at least one of it measured."""
    if not (finite_number(control_period_s) and control_period_s > 0):
        raise ValueError(f"control_period_s must be > 0, got {control_period_s}")
    window = ticks_in(config.window_s, control_period_s, "window_s")
    if window < 1:
        raise ValueError(f"window_s must be at least one control period ({control_period_s:g} s), "
                         f"got {config.window_s:g}")
    settle = ticks_in(config.settle_s, control_period_s, "settle_s")
    if settle >= window:  # shorter in seconds, but as long in ticks
        raise ValueError(f"settle_s ({config.settle_s!r}) leaves no tick of the {config.window_s:g} s window "
                         f"measured at a control period of {control_period_s:g} s")
    return window, settle


@dataclass(frozen=True)
class WindowReward:
    window: int
    t_end_s: float
    reward_m_s: float


class RewardMeter:
    """Turns the centre-of-mass track, one sample per tick, into one reward per window."""

    def __init__(self, config: RewardConfig, control_period_s: float):
        self.config = config
        self.ticks_per_window, self.settle_ticks = window_ticks(config, control_period_s)
        self.control_period_s = float(control_period_s)  # settings may say 1 for 1.0 s: a window's end time is a float
        self.measured_s = (self.ticks_per_window - self.settle_ticks) * self.control_period_s
        self._start: dict[int, tuple[float, float]] = {}

    def windows_disagree(self, controller: dict) -> str | None:
        """Why the modules, under the ``controller`` settings a world serves beside this meter's,
        would count windows otherwise than it (their ``ticks_per_window``, where they give
        one, is not this window in control periods), or None. The launcher's world serves
        them alike; a world written by hand may not."""
        if "ticks_per_window" in controller and controller["ticks_per_window"] != self.ticks_per_window:
            return (f"controller.ticks_per_window is {controller['ticks_per_window']!r}, but reward.window_s "
                    f"{self.config.window_s:g} s is {self.ticks_per_window} control periods of "
                    f"{self.control_period_s:g} s: the modules would count windows otherwise than the broadcaster")
        return None

    def on_tick(self, tick: int, com_xy: tuple[float, float]) -> WindowReward | None:
        """Feed the centre of mass (m) at the start of a tick; returns the reward of the
        window that ends at this tick, if one does (infinite if the displacement overflows)."""
        window, phase = divmod(tick, self.ticks_per_window)
        result = None
        if phase == 0 and window > 0 and (window - 1) in self._start:
            x0, y0 = self._start.pop(window - 1)
            try:
                distance = math.sqrt((com_xy[0] - x0) ** 2 + (com_xy[1] - y0) ** 2)
            except OverflowError:  # a track out beyond 1e154 m; the next window's start is still kept
                distance = math.inf
            result = WindowReward(window - 1, tick * self.control_period_s, distance / self.measured_s)
        if phase == self.settle_ticks:
            # Only this window's start can still be used: one whose end sample was lost goes.
            self._start = {window: (float(com_xy[0]), float(com_xy[1]))}
        return result
