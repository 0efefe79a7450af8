"""One module's controller: its CPG and its learner, driven tick by tick (no IO).

At tick k the controller (1) at a window boundary hands the reward of the window that
just ended to its learner and switches to the next window's parameters, (2) outputs the
servo set-points of its current oscillator state, (3) integrates its oscillators over one
control period with the neighbours' clock states received in their tick k − 1 messages,
and (4) outputs its own new clock state, which the neighbours use at tick k + 1.
The same object runs inside a module process and inside the in-process engine.
"""

from __future__ import annotations

import json
import math
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from bus.schema import MESSAGE_COUNT_LIMIT, UNREPORTED, WINDOW_KIND
from bus.validate import Diverged, RunCannotGoOn, finite_number, missing_keys, require_count
from module_agent.cpg import AMPLITUDE_RANGE_RAD, N_MOTORS, CpgConfig, ModuleCpg, unscale
from module_agent.learners import (Learner, SpsaConfig, check_learner_state, check_scaled, checked_theta, freeze,
                                  restore_learner, starts_iteration)


@dataclass(frozen=True)
class TickOutput:
    setpoints_rad: tuple[float, float, float]
    clock: tuple[float, float]


@dataclass(frozen=True)
class WindowStart:
    """Reported when a reward window begins: its index, kind and the scaled parameters run."""

    window: int
    kind: str
    theta_run: np.ndarray
    theta_estimate: np.ndarray
    iteration: int


CHECKPOINT_KEYS = ("window", "last_tick", "kind", "theta_run", "learner", "cpg")
"""The fields of a module's checkpoint (ModuleController.checkpoint)."""


def check_checkpoint(data) -> None:
    """ValueError naming what a checkpoint read back from a file (ModuleController.checkpoint)
    lacks or holds out of its range: resuming from it could not run, or would run nonsense."""
    missing = missing_keys(data, CHECKPOINT_KEYS)
    if missing:
        raise ValueError(f"no {', '.join(missing)}")
    require_count("window", data["window"], MESSAGE_COUNT_LIMIT)
    require_count("last_tick", data["last_tick"], MESSAGE_COUNT_LIMIT)
    if not (isinstance(data["kind"], str) and WINDOW_KIND.fullmatch(data["kind"])):
        raise ValueError(f"kind must match {WINDOW_KIND.pattern}")
    check_scaled("theta_run", data["theta_run"])
    cpg = data["cpg"]
    for axis in ("x", "y"):
        values = cpg.get(axis) if isinstance(cpg, dict) else None
        if not (isinstance(values, list) and len(values) == N_MOTORS + 1 and all(finite_number(v) for v in values)):
            raise ValueError(f"cpg.{axis} must be {N_MOTORS + 1} finite numbers")
    check_learner_state(data["learner"])


RESTORED_RADIUS_LIMIT = 10.0
"""How far beyond its largest limit cycle a restored oscillator may be (check_reachable)."""


def check_reachable(snapshot: dict, config: CpgConfig) -> None:
    """ValueError for an oscillator state (ModuleCpg.snapshot) that no run of this configuration
    reaches: a clock at the origin (it would never leave it), or a radius beyond
    RESTORED_RADIUS_LIMIT times the largest limit cycle (RK4 would diverge)."""
    radii = np.hypot(snapshot["x"], snapshot["y"])
    largest = RESTORED_RADIUS_LIMIT * max(config.clock_radius, AMPLITUDE_RANGE_RAD[1])
    if not (radii[0] > 0 and np.all(radii <= largest)):
        raise ValueError(f"its oscillators' radii {', '.join(f'{r:.3g}' for r in radii)} must be at most "
                         f"{largest:.3g}, the clock's above 0")


class OscillatorsDiverged(Diverged):
    """A module's oscillators reached NaN or infinity (settings too stiff for the integrator's step)."""


class LearnerFailed(RunCannotGoOn):
    """A learner raised, or broke its contract (a window kind that is no WINDOW_KIND, θ not
    in [0, 1]^9): a learner package's bug, which both engines end the run with alike."""


Returned = TypeVar("Returned")


def _failed(learner: Learner, window: int, what: str) -> LearnerFailed:
    return LearnerFailed(f"learner {learner.name!r}, window {window}: {what}")


def _check_estimate(learner: Learner, window: int, after: str) -> None:
    """LearnerFailed unless the learner's estimate is a θ after its method ``after``, as the
    Learner base class keeps it: a float array (checkpoints and status messages take it so)."""
    theta = learner.theta
    if not (isinstance(theta, np.ndarray) and theta.dtype == np.float64):
        what = f"an array of {theta.dtype}" if isinstance(theta, np.ndarray) else f"a {type(theta).__name__}"
        raise _failed(learner, window, f"its estimate θ after {after} is {what}, not an array of float64")
    try:
        checked_theta(theta, f"its estimate θ after {after}")
    except ValueError as err:
        raise _failed(learner, window, str(err)) from None


def _checked_window(learner: Learner, window: int, returned) -> tuple[np.ndarray, str]:
    """What ``learner.window_params()`` returned for the window, as the controller runs it:
    (θ to run, kind). LearnerFailed unless it is such a pair and the learner's estimate is a θ
    too (checked here, so that both engines refuse a learner's bug alike)."""
    if not (isinstance(returned, tuple) and len(returned) == 2):
        raise _failed(learner, window, f"window_params returned {returned!r}, not a pair (θ, kind)")
    theta_run, kind = returned
    if not (isinstance(kind, str) and WINDOW_KIND.fullmatch(kind)):
        raise _failed(learner, window, f"it calls the window {kind!r}; a window kind must match {WINDOW_KIND.pattern}")
    if kind == UNREPORTED:
        raise _failed(learner, window, f"it calls the window {kind!r}, rewards.csv's word for a window no module "
                                       "reported")
    _check_estimate(learner, window, "window_params")
    try:
        return checked_theta(theta_run, "the θ it runs"), kind
    except (ValueError, TypeError) as err:
        raise _failed(learner, window, str(err)) from None


def _learners_own_frame(learner: Learner, tb) -> traceback.FrameSummary:
    """The innermost frame of a traceback in the learner's own code: its module's file, or
    the folders of the package that module is part of; the innermost frame if none is."""
    module = str(type(learner).__module__)
    top = sys.modules.get(module.partition(".")[0])
    own = [Path(folder).resolve() for folder in getattr(top, "__path__", ())]
    own += [Path(file).resolve() for file in [getattr(sys.modules.get(module), "__file__", None)] if file]
    frames = traceback.extract_tb(tb)
    for frame in reversed(frames):
        path = Path(frame.filename).resolve()
        if any(path == place or place in path.parents for place in own):
            return frame
    return frames[-1]


def _from_learner(learner: Learner, method: str, call: Callable[[], Returned]) -> Returned:
    """What ``call`` (the learner's ``method``) returns; LearnerFailed, naming where in the
    learner's code, for any exception it raises."""
    try:
        return call()
    except Exception as err:
        frame = _learners_own_frame(learner, err.__traceback__)
        raise LearnerFailed(f"learner {learner.name!r} failed in {method} ({Path(frame.filename).name}:{frame.lineno}): "
                            f"{type(err).__name__}: {err}") from err


def _checked_state(learner: Learner, window: int) -> dict:
    """``learner.state()``; LearnerFailed unless it is plain JSON, as a checkpoint is written
    (a NumPy array or integer in it would stop a module process at its first checkpoint) and
    read back (a tuple would come back a list, a key 1 the string "1", and NaN is no JSON)."""
    state = _from_learner(learner, "state", learner.state)
    try:
        text = json.dumps(state, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise _failed(learner, window, f"its state() is no plain JSON, as a checkpoint needs: {err}") from None
    if json.loads(text) != state:
        raise _failed(learner, window, "its state() is no plain JSON, as a checkpoint needs: read back, it is "
                                       "another (a tuple for a list, a key that is no string, a NaN?)")
    return state


class ModuleController:
    """neighbours: ids of the modules physically plugged into this one. Coupling terms are
    summed in sorted id order so that every engine computes the same bits."""

    def __init__(
        self,
        module_id: str,
        neighbours: list[str],
        cpg_config: CpgConfig,
        learner: Learner,
        ticks_per_window: int,
        control_period_s: float,
        freeze_at_window: int | None = None,
    ):
        if ticks_per_window < 1:
            raise ValueError(f"ticks_per_window must be >= 1, got {ticks_per_window}")
        self.module_id = module_id
        self.neighbours = sorted(neighbours)
        self.learner = learner
        self.ticks_per_window = ticks_per_window
        self.control_period_s = control_period_s
        self.freeze_at_window = freeze_at_window
        self.window = -1
        self.kind = ""
        self.window_from_start = False
        """Whether this controller has run every tick of the current window since its first."""
        self.last_tick: int | None = None
        """The last tick run (None: none yet)."""
        self.cpg = ModuleCpg(cpg_config, unscale(learner.theta))
        self.last_window: WindowStart | None = None
        self.iteration_start_state: dict | None = None
        """The learner's ``state()`` at the start of the current iteration, what a checkpoint holds:
        taken in both engines, so that a learner whose state is no JSON fails in either alike."""

    def set_neighbours(self, neighbours: list[str]) -> None:
        """A module was plugged into or unplugged from this one."""
        self.neighbours = sorted(neighbours)

    def starts_window(self, tick: int) -> bool:
        """True if ``tick`` is the first tick this controller sees of a new reward window
        (normally the window's first tick; later if the module missed ticks)."""
        return tick // self.ticks_per_window != self.window

    def ran_window_before(self, tick: int) -> bool:
        """True if this controller ran every tick of the window that ends just before ``tick``
        (a window's first tick), the last one included: only then is its reward learnt from."""
        return (tick % self.ticks_per_window == 0 and self.window == tick // self.ticks_per_window - 1
                and self.window_from_start and self.last_tick == tick - 1)

    def begin_window(self, tick: int, reward_m_s: float | None) -> WindowStart:
        """Close the previous window with its reward (None: no reward arrived, no update)
        and start the window that this tick belongs to. A reward is only learnt from if
        this controller ran the whole of the window it measures."""
        self.finish(tick, reward_m_s)
        self.window, self.window_from_start = tick // self.ticks_per_window, tick % self.ticks_per_window == 0
        if self.freeze_at_window is not None and self.window >= self.freeze_at_window and self.learner.name != "frozen":
            self.learner = freeze(self.learner)
        learner = self.learner
        _from_learner(learner, "align", lambda: learner.align(self.window))
        theta_run, self.kind = _checked_window(learner, self.window,
                                               _from_learner(learner, "window_params", learner.window_params))
        self.cpg.set_params(unscale(theta_run))
        if starts_iteration(self.window):
            self.iteration_start_state = _checked_state(learner, self.window)
        self.last_window = WindowStart(self.window, self.kind, theta_run, self.learner.theta.copy(), self.learner.iteration)
        return self.last_window

    def checkpoint(self) -> dict:
        """The controller's state as plain JSON-able values (see ``restore``), CHECKPOINT_KEYS, at
        an iteration's start (where module_agent writes it)."""
        return {"window": self.window, "last_tick": self.last_tick, "kind": self.kind,
                "theta_run": self.last_window.theta_run.tolist(), "learner": self.iteration_start_state,
                "cpg": self.cpg.snapshot()}

    def restore(self, checkpoint: dict, spsa: SpsaConfig) -> None:
        """Continue from a checkpoint: learner estimate, iteration, random stream and oscillator
        state; ValueError for one that check_checkpoint refuses, of another learner than this
        run's, or with oscillators no run reaches (check_reachable). A restarted process has
        missed ticks of the checkpoint's window, so it does not learn from that window's reward,
        and its oscillators run on through the ticks it missed (on_tick)."""
        check_checkpoint(checkpoint)
        expected = "frozen" if self.freeze_at_window is not None and checkpoint["window"] >= self.freeze_at_window \
            else self.learner.name
        if checkpoint["learner"]["name"] != expected:
            raise ValueError(f"it holds a {checkpoint['learner']['name']} learner, where this run's module runs {expected}")
        self.learner = restore_learner(checkpoint["learner"], spsa)
        self.iteration_start_state = checkpoint["learner"]
        self.window, self.kind = int(checkpoint["window"]), checkpoint["kind"]
        last_tick = int(checkpoint["last_tick"])
        if last_tick // self.ticks_per_window != self.window:
            raise ValueError(f"its last tick {last_tick} is not in its window {self.window} of "
                             f"{self.ticks_per_window} ticks")
        self.window_from_start = False
        # The tick the oscillators' state was saved after: the window's first, or a later one
        # for a module that had missed the window's first ticks.
        self.last_tick = last_tick
        theta_run = np.array(checkpoint["theta_run"], dtype=float)
        self.cpg.set_params(unscale(theta_run))
        check_reachable(checkpoint["cpg"], self.cpg.config)
        self.cpg.restore(checkpoint["cpg"])
        self.last_window = WindowStart(self.window, self.kind, theta_run, self.learner.theta.copy(), self.learner.iteration)

    def finish(self, tick: int, reward_m_s: float | None) -> None:
        """Deliver the reward of the window that ends before ``tick`` to the learner, if this
        controller ran the whole of that window: each window's start does (``begin_window``),
        and the shells at the run's end (``tick``: its number of ticks), so that the last
        iteration completes."""
        if reward_m_s is not None and self.ran_window_before(tick):
            _from_learner(self.learner, "observe", lambda: self.learner.observe(reward_m_s))
            _check_estimate(self.learner, self.window, "observe")

    def on_tick(self, tick: int, neighbour_clocks: dict[str, tuple[float, float]], reward_m_s: float | None = None) -> TickOutput:
        """One control tick; reward_m_s is the reward of the window that ended where this tick's
        window began (None: none, or no window ended there).

        Ticks may be missed (a process that hung, or ran behind in realtime): the oscillators
        then run on through them first, uncoupled from the neighbours, whose states of then
        are unknown, so that the gait keeps to robot time (at most a window of ticks), and a
        window with a missed tick is not learnt from: its reward measures a gait that this
        module did not run through."""
        if self.last_tick is not None:
            if tick <= self.last_tick:
                raise ValueError(f"tick {tick} after tick {self.last_tick}: ticks run forwards only")
            for missed in range(max(self.last_tick + 1, tick - self.ticks_per_window), tick):
                if self.starts_window(missed):  # the missed ticks of a new window run its parameters
                    ends_rewarded_window = missed == tick - tick % self.ticks_per_window  # this tick's window's start
                    self.begin_window(missed, reward_m_s if ends_rewarded_window else None)
                self.cpg.step(self.control_period_s, [])
        if self.starts_window(tick):
            self.begin_window(tick, reward_m_s)
        elif self.last_tick is not None and tick != self.last_tick + 1:
            self.window_from_start = False
        self.last_tick = tick
        setpoints = self.cpg.setpoints()
        clocks = [neighbour_clocks[n] for n in self.neighbours if n in neighbour_clocks]
        self.cpg.step(self.control_period_s, clocks)
        out = TickOutput(setpoints, self.cpg.clock_state)
        if not all(math.isfinite(value) for value in (*out.setpoints_rad, *out.clock)):  # so both engines stop alike
            raise OscillatorsDiverged(
                f"module {self.module_id}'s oscillators diverged (NaN/Inf) at tick {tick}: their settings are too "
                f"stiff for RK4 at a {self.control_period_s / self.cpg.config.substeps * 1000:g} ms step "
                "(--cpg substeps=N divides it)")
        return out
