"""The in-process engine: world, reward meter and every module controller in one loop.

It runs the very objects the processes of the distributed engine run, in the order the
lockstep protocol of docs/wire.md §9 defines, so both engines compute the same bits.

A run can save its whole state at its end (``STATE_FILE``) and another run can continue
from it (a *branch*): the branch computes the same bits as one run straight through, which
lets the failure experiment share its first 2000 s with the Type 1 learning trials.
"""

from __future__ import annotations

import dataclasses
import pickle
import time
from pathlib import Path
from typing import Callable

import numpy as np

from bus.runtime import written_then_renamed
from launch.config import Failure, RunConfig, completed_iteration
from launch.recorder import RunRecorder
from module_agent.controller import ModuleController
from module_agent.settings import build_controller
from reward_broadcaster.core import RewardMeter
from world_sim.morphology import Morphology
from world_sim.morphosis import Change, by_tick, change_event
from world_sim.world import World, tick_timing

Progress = Callable[[RunRecorder], None]
STATE_FILE = "state.pkl"
"""A run's whole in-process state at its end, before the last window's reward is used (pickle)."""
STATE_VERSION = 20
"""Bumped whenever a pickled object changes its attributes or the bits it computes (2: the world's
speed limiter and the oscillators cache constants; 3: the oscillator state is one array, the
limiter has work space; 4: the physics loop compiled whole, the limiter's own solve; 5: the
limiter grows its set of braked joints until none is over the top speed; 6: the world counts the
changes of that set; 7: the world tracks whether the robot is upside down; 8: SPSA keeps the
kind of its coming window, aligned to the robot's window pairs; 9: the physics has the servo's
torque at top speed; 10: braked steps integrate the positions again from the step's start;
11: each hemisphere collides as its own hull, no longer a whole sphere on the outer one;
12: contacts bounce as ODE's do, the world counts the bounces; 13: a controller learns only
from windows it ran from their first tick; 14: each hemisphere has a solid hemisphere's inertia;
15: SPSA remembers the window it was last aligned to; 16: the controller keeps its last tick;
17: the world keeps how far its robot reaches; 18: a failing module's servos drive it to its
lock, World.locking; 19: the robot model drops its joint list and spawn height; 20: the
controller keeps its learner's state of the iteration's start).
tests/unit/launch/test_state_layout.py fails on a change of attributes without a bump."""
BRANCH_MAY_CHANGE = frozenset({"duration_s", "failures", "freeze_on_fail", "engine"})
"""RunConfig fields a branch may set differently from the run it continues."""


class BranchError(ValueError):
    """A run cannot continue from the saved state it was given; the message says why."""


def apply_failures(config: RunConfig, world: World, tick: int, recorder: RunRecorder) -> None:
    for failure in sorted(config.failures, key=lambda f: f.module):  # the world process's order
        if config.failure_tick(failure) == tick:
            world.lock_module(failure.module)
            recorder.event(world.sim_time_s, "module_failed", module=failure.module, locked_at="initial")


@dataclasses.dataclass
class EngineState:
    """Everything the loop carries from one tick to the next (at the top of ``tick``)."""

    tick: int
    world: World
    controllers: dict[str, ModuleController]
    meter: RewardMeter
    kinds: dict[int, str]
    clocks: dict[str, tuple[float, float]]
    new_links: set[tuple[str, str]] = dataclasses.field(default_factory=set)
    """(sender, receiver) links plugged in at this tick: they carry clock states from this tick on."""

    def change(self, change: Change, morphology: Morphology, settings, recorder: RunRecorder) -> None:
        """Attach or detach a module at its tick, after the reward meter has seen the robot's
        centre of mass and before the modules compute their set-points."""
        neighbours = morphology.neighbours()
        if change.kind == "attach":
            self.world.attach(morphology, change.module)
            self.controllers[change.module] = build_controller(change.module, neighbours[change.module], settings)
            self.new_links |= {pair for n in neighbours[change.module] for pair in ((n, change.module), (change.module, n))}
        else:
            self.world.detach(morphology, change.module)
            del self.controllers[change.module]
        for module_id, controller in self.controllers.items():
            controller.set_neighbours(neighbours[module_id])
        recorder.event(self.world.sim_time_s, change.event, **change_event(change, morphology))


def fresh_state(config: RunConfig, morphology: Morphology, world: World | None = None) -> EngineState:
    world = world or World(morphology, config.world)
    neighbours = morphology.neighbours()
    settings = config.controller_settings()
    controllers = {m: build_controller(m, neighbours[m], settings) for m in morphology.module_ids}
    return EngineState(0, world, controllers, RewardMeter(config.reward, config.control_period_s), {}, {})


RECORDED_FILES = ("rewards.csv", "theta.csv", "events.jsonl")


def save_state(path: Path, state: EngineState, config: RunConfig, run_dir: Path) -> None:
    """Pickle the engine state with the config and the run's files written so far."""
    files = {name: (run_dir / name).read_text() for name in RECORDED_FILES}
    with written_then_renamed(path, path.with_suffix(".tmp")) as partial, open(partial, "wb") as f:
        pickle.dump({"version": STATE_VERSION, "config": config.to_dict(), "state": state, "files": files}, f)


def load_branch(path: Path, config: RunConfig, recorder: RunRecorder) -> EngineState:
    """The saved state of ``path``, set up to continue as ``config``; the recorder gets
    the saved run's files up to the branch point. Only unpickle files you made yourself."""
    try:
        with open(path, "rb") as f:
            saved = pickle.load(f)
    # Unpickling runs the saved classes' code: one saved by another version of it can fail in
    # any way (a class or module that is gone, an MjModel of another MuJoCo).
    except Exception as err:
        raise BranchError(f"cannot read the saved state {path}: {type(err).__name__}: {err}") from err
    if saved.get("version") != STATE_VERSION:
        raise BranchError(f"{path} holds state version {saved.get('version')}, this code reads {STATE_VERSION}")
    differing = config.differences(saved["config"], BRANCH_MAY_CHANGE)
    if differing:
        raise BranchError(f"{path} was run with other settings ({', '.join(differing)} differ); a branch may only "
                          f"change {', '.join(sorted(BRANCH_MAY_CHANGE))}")
    state: EngineState = saved["state"]
    if state.tick > config.n_ticks:
        raise BranchError(f"{path} ends at tick {state.tick}, after this run's last tick {config.n_ticks}")
    # The saved world already holds the failures before its end locked: the branch must name
    # them as they were (render and a rerun read them from config.json), and no other.
    def before_the_end(failures) -> list[tuple[int, str]]:
        return sorted((tick, f.module) for f in failures if (tick := config.failure_tick(f)) < state.tick)

    happened = before_the_end(Failure(**f) for f in saved["config"]["failures"])
    early = before_the_end(config.failures)
    if early != happened:
        def named(failures):
            return ", ".join(f"{m}@{t * config.control_period_s:g}" for t, m in failures) or "none"
        raise BranchError(f"the failures before the saved state's end ({state.tick * config.control_period_s:g} s) "
                          f"must be the saved run's ({named(happened)}), got {named(early)}")
    for controller in state.controllers.values():
        controller.freeze_at_window = config.freeze_at_window
    recorder.restore_files(saved["files"])
    # The saved rows end a window before the state does (its last reward is the branch's to
    # record), and only what the branch simulates counts in its real-time factor.
    recorder.sim_time_at_start_s = state.tick * config.control_period_s
    return state


def run_inproc(
    config: RunConfig,
    morphology: Morphology,
    recorder: RunRecorder,
    progress: Progress | None = None,
    world: World | None = None,
    branch_from: Path | None = None,
    save_state_to: Path | None = None,
) -> World:
    """Run the whole experiment (or its rest, continuing from ``branch_from``'s saved state);
    returns the world in its final state. ``save_state_to``: where to save the state at the end."""
    if branch_from is not None:
        state = load_branch(branch_from, config, recorder)
    else:
        state = fresh_state(config, morphology, world)
    world, controllers, meter, kinds = state.world, state.controllers, state.meter, state.kinds
    changes = by_tick(config.changes(morphology))
    settings = config.controller_settings()
    tick_wall_s = np.zeros(config.n_ticks - state.tick)
    previous = time.perf_counter()
    for tick in range(state.tick, config.n_ticks + 1):
        now = time.perf_counter()
        if tick > state.tick:
            tick_wall_s[tick - state.tick - 1] = now - previous
        previous = now
        if tick == config.n_ticks and save_state_to is not None:
            save_state(save_state_to, dataclasses.replace(state, tick=tick), config, recorder.out_dir)
        measured = meter.on_tick(tick, world.com_xy())
        reward = None
        if measured is not None:
            reward = measured.reward_m_s
            recorder.reward(measured.window, measured.t_end_s, reward, kinds.pop(measured.window))
            if progress:
                progress(recorder)
        if tick == config.n_ticks:
            for controller in controllers.values():
                controller.finish(tick, reward)
            recorder.theta(config.final_iteration, world.sim_time_s,
                           {m: c.learner.theta for m, c in controllers.items()})
            recorder.ticks_timed(tick_timing(tick_wall_s))
            break
        for change, shape in changes.get(tick, ()):
            state.change(change, shape, settings, recorder)
        apply_failures(config, world, tick, recorder)
        new_clocks = {}
        for module_id, controller in controllers.items():
            inputs = {n: state.clocks[n] for n in controller.neighbours
                      if n in state.clocks and (n, module_id) not in state.new_links}
            out = controller.on_tick(tick, inputs, reward)
            world.set_targets(module_id, out.setpoints_rad)
            new_clocks[module_id] = out.clock
        if tick % config.ticks_per_window == 0:
            start = controllers[world.morphology.root].last_window
            kinds[start.window] = start.kind
            iteration = completed_iteration(start.window)
            if iteration is not None:
                recorder.theta(iteration, world.sim_time_s, {m: c.last_window.theta_estimate for m, c in controllers.items()})
        state.clocks, state.new_links = new_clocks, set()
        world.step()
        posture = world.posture_change()
        if posture is not None:
            recorder.event(world.sim_time_s, posture[0], **posture[1])
    return world
