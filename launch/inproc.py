"""The in-process engine: world, reward meter and every module controller in one loop.

It runs the very objects the processes of the distributed engine run, in the order the
lockstep protocol of DESIGN.md §2 defines, so both engines compute the same bits.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from launch.config import WINDOWS_PER_ITERATION, RunConfig
from launch.recorder import RunRecorder
from module_agent.controller import WindowStart
from module_agent.settings import build_controller
from reward_broadcaster.core import RewardMeter
from world_sim.morphology import Morphology
from world_sim.world import World, tick_timing

Progress = Callable[[RunRecorder], None]


def completed_iteration(start: WindowStart) -> int | None:
    """The iteration whose estimate θ a window start reports, if it starts a new iteration."""
    if start.window > 0 and start.window % WINDOWS_PER_ITERATION == 0:
        return start.window // WINDOWS_PER_ITERATION
    return None


def apply_failures(config: RunConfig, world: World, tick: int, recorder: RunRecorder) -> None:
    for failure in config.failures:
        if config.failure_tick(failure) == tick:
            world.lock_module(failure.module)
            recorder.event(world.sim_time_s, "module_failed", module=failure.module, locked_at="initial")


def run_inproc(
    config: RunConfig,
    morphology: Morphology,
    recorder: RunRecorder,
    progress: Progress | None = None,
    world: World | None = None,
) -> World:
    """Run the whole experiment; returns the world in its final state."""
    world = world or World(morphology, config.world)
    neighbours = morphology.neighbours()
    settings = config.controller_settings()
    controllers = {m: build_controller(m, neighbours[m], settings) for m in morphology.module_ids}
    meter = RewardMeter(config.reward, config.control_period_s)
    kinds: dict[int, str] = {}
    clocks: dict[str, tuple[float, float]] = {}
    tick_wall_s = np.zeros(config.n_ticks)
    previous = time.perf_counter()
    for tick in range(config.n_ticks + 1):
        now = time.perf_counter()
        if tick > 0:
            tick_wall_s[tick - 1] = now - previous
        previous = now
        measured = meter.on_tick(tick, world.com_xy())
        reward = None
        if measured is not None:
            reward = measured.reward_m_s
            recorder.reward(measured.window, measured.t_end_s, reward, kinds.pop(measured.window))
            if progress:
                progress(recorder)
        if tick == config.n_ticks:
            for controller in controllers.values():
                controller.finish(reward)
            recorder.theta(config.n_windows // WINDOWS_PER_ITERATION, world.sim_time_s,
                           {m: c.learner.theta for m, c in controllers.items()})
            recorder.extra_summary.update(tick_timing(tick_wall_s))
            break
        apply_failures(config, world, tick, recorder)
        new_clocks = {}
        for module_id, controller in controllers.items():
            inputs = {n: clocks[n] for n in controller.neighbours if n in clocks}
            out = controller.on_tick(tick, inputs, reward)
            world.set_targets(module_id, out.setpoints_rad)
            new_clocks[module_id] = out.clock
        if tick % config.ticks_per_window == 0:
            start = controller.last_window
            kinds[start.window] = start.kind
            iteration = completed_iteration(start)
            if iteration is not None:
                recorder.theta(iteration, world.sim_time_s, {m: c.last_window.theta_estimate for m, c in controllers.items()})
        clocks = new_clocks
        world.step()
    return world
