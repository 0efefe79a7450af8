"""The Zenoh engine's launcher ends a run only when the last window's reward is recorded."""

import json

from bus.schema import Event, Reward, Status
from launch.config import WINDOWS_PER_ITERATION, RunConfig
from launch.distributed import Collector
from launch.recorder import RunRecorder

THETA = (0.5,) * 9


def test_the_run_is_not_over_before_the_last_reward_is_in(tmp_path):
    config = RunConfig(robot="type1", duration_s=10.0)  # 4 windows of 2.5 s
    modules = ("front", "hind")
    recorder = RunRecorder(tmp_path, config.to_dict(), WINDOWS_PER_ITERATION, config.reward.window_s)
    collector = Collector(config, modules, recorder, progress=None)
    for window in range(config.n_windows):
        for module in modules:
            collector.on_status(Status(module, window, "plus" if window % 2 == 0 else "minus",
                                       window // WINDOWS_PER_ITERATION,
                                       THETA, THETA, False, 0))
    for window in range(config.n_windows - 1):
        collector.on_reward(Reward(window, 2.5 * (window + 1), 0.1))
    collector.on_event(Event(10.0, "timing", json.dumps({"ticking_wall_s": 1.0})))
    for module in modules:  # sent once the modules had the last reward, which the launcher has not yet
        collector.on_status(Status(module, config.n_windows, "plus", config.n_windows // WINDOWS_PER_ITERATION,
                                   THETA, THETA, True, 0))
    assert not collector.done(set(modules))
    collector.on_reward(Reward(config.n_windows - 1, 10.0, 0.1))
    assert collector.done(set(modules))
    assert len(recorder.rewards) == config.n_windows
