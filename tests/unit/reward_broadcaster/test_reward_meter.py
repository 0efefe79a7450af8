"""RewardMeter (paper §4): y = √(Δx² + Δy²) / T of the COM per window."""

from __future__ import annotations

import math
import re

import pytest

from reward_broadcaster.core import RewardConfig, RewardMeter, ticks_in

DT = 0.02


def feed(meter: RewardMeter, track, ticks: int):
    """Feed com_xy = track(t) at the start of each tick; return the rewards produced,
    with the tick at which each came."""
    out = []
    for tick in range(ticks):
        result = meter.on_tick(tick, track(tick * DT))
        if result is not None:
            out.append((tick, result))
    return out


@pytest.mark.parametrize("v", [(0.03, 0.04), (-0.2, 0.2), (0.0123, -0.0456)])
def test_constant_velocity_reward_is_speed(v):
    meter = RewardMeter(RewardConfig(window_s=2.0), DT)
    x0, y0 = 1.7, -3.2
    rewards = feed(meter, lambda t: (x0 + v[0] * t, y0 + v[1] * t), 5 * 100 + 1)
    assert [r.window for _, r in rewards] == [0, 1, 2, 3, 4]
    for tick, r in rewards:
        assert tick == (r.window + 1) * 100
        assert r.t_end_s == pytest.approx((r.window + 1) * 2.0, abs=1e-12)
        assert r.reward_m_s == pytest.approx(math.hypot(*v), abs=1e-12)


def test_settle_excludes_start_of_window():
    """In the first 0.5 s of every window the COM races off at 3 m/s, then moves at v: with
    settle_s = 0.5 the reward is exactly |v| (the distance over the 1.5 s measured)."""
    v, wild = (0.06, -0.08), (3.0, -1.0)
    ticks_per_window, settle_ticks = 100, 25
    positions = [(0.4, 0.9)]  # COM at the start of each tick, piecewise constant velocity
    for tick in range(3 * ticks_per_window):
        u = wild if tick % ticks_per_window < settle_ticks else v
        x, y = positions[-1]
        positions.append((x + u[0] * DT, y + u[1] * DT))

    meter = RewardMeter(RewardConfig(window_s=2.0, settle_s=0.5), DT)
    assert meter.measured_s == pytest.approx(1.5)
    rewards = feed(meter, lambda t: positions[round(t / DT)], len(positions))
    assert [r.window for _, r in rewards] == [0, 1, 2]
    for _, r in rewards:
        assert r.reward_m_s == pytest.approx(math.hypot(*v), abs=1e-12)
        assert r.t_end_s == pytest.approx((r.window + 1) * 2.0, abs=1e-12)

    # Without the settling time the same track gives a very different reward.
    unsettled = feed(RewardMeter(RewardConfig(window_s=2.0), DT), lambda t: positions[round(t / DT)], len(positions))
    assert all(abs(r.reward_m_s - math.hypot(*v)) > 0.1 for _, r in unsettled)


def test_no_reward_before_first_window_ends_and_none_between():
    meter = RewardMeter(RewardConfig(window_s=1.0), DT)
    results = [meter.on_tick(tick, (0.01 * tick, 0.0)) for tick in range(50)]
    assert all(r is None for r in results)
    r = meter.on_tick(50, (0.5, 0.0))
    assert r is not None and r.window == 0 and r.t_end_s == pytest.approx(1.0)
    assert r.reward_m_s == pytest.approx(0.5, abs=1e-12)


def test_starting_mid_run_skips_the_partial_window():
    """A meter that first sees tick 130 (windows of 100 ticks) reports from window 2 on."""
    meter = RewardMeter(RewardConfig(window_s=2.0), DT)
    out = [(t, meter.on_tick(t, (0.1 * t * DT, 0.0))) for t in range(130, 401)]
    rewards = [r for _, r in out if r is not None]
    assert [r.window for r in rewards] == [2, 3]
    assert all(r.reward_m_s == pytest.approx(0.1, abs=1e-12) for r in rewards)


def test_config_validation():
    with pytest.raises(ValueError, match="^window_s must be > 0"):
        RewardConfig(window_s=0.0)
    with pytest.raises(ValueError, match=r"^settle_s must be in \[0, window_s"):
        RewardConfig(window_s=2.0, settle_s=2.0)
    with pytest.raises(ValueError, match="^window_s must be a multiple of the control period"):
        RewardMeter(RewardConfig(window_s=2.01), DT)  # not a whole number of ticks
    assert ticks_in(2.0, 0.02, "window_s") == 100


@pytest.mark.parametrize("config, control_period_s, problem", [
    (RewardConfig(window_s=2.5, settle_s=2.4999999999), DT, "leaves no tick of the 2.5 s window measured"),
    (RewardConfig(), -0.02, "control_period_s must be > 0, got -0.02"),
    (RewardConfig(), math.nan, "control_period_s must be > 0, got nan"),
])
def test_a_meter_that_would_never_give_a_reward_is_refused(config, control_period_s, problem):
    """A settle within 1e-9 of the window rounds to the whole window in ticks, and a negative
    control period to negative windows: either meter would run without ever giving a reward."""
    with pytest.raises(ValueError, match=re.escape(problem)):
        RewardMeter(config, control_period_s)


def test_a_lost_boundary_sample_costs_the_two_windows_it_ends_and_starts_and_keeps_nothing():
    """Without the pose of tick 200 (windows of 100 ticks) neither window 1 (no end) nor
    window 2 (no start) can be measured; the meter holds no start for them after."""
    meter = RewardMeter(RewardConfig(window_s=2.0), DT)
    rewards = [meter.on_tick(t, (0.1 * t * DT, 0.0)) for t in range(501) if t != 200]
    assert [r.window for r in rewards if r is not None] == [0, 3, 4]
    assert list(meter._start) == [5]


@pytest.mark.parametrize("track, expected_m_s", [
    (lambda t: (0.05 * math.sin(math.pi * t / 2.0), 0.0), 0.0),  # out 5 cm and back within the window
    (lambda t: (0.1 * math.cos(math.pi * t), 0.1 * math.sin(math.pi * t)), 0.0),  # a whole circle
    (lambda t: (0.03 * t + 0.04 * math.sin(2 * math.pi * t), 0.02 * math.sin(6 * math.pi * t)), 0.03),  # drift + wiggle
])
def test_the_reward_is_the_displacement_over_the_window_not_the_path(track, expected_m_s):
    """The paper's √(Δx² + Δy²)/T: a robot that sways and comes back has not moved."""
    meter = RewardMeter(RewardConfig(window_s=2.0), DT)
    rewards = feed(meter, track, 3 * 100 + 1)
    assert [r.window for _, r in rewards] == [0, 1, 2]
    assert all(r.reward_m_s == pytest.approx(expected_m_s, abs=1e-9) for _, r in rewards)


@pytest.mark.parametrize("fields, problem", [
    ({"window_s": "2.5"}, "window_s must be a finite number, got '2.5'"),
    ({"window_s": 0.0}, "window_s must be > 0, got 0.0"),
    ({"settle_s": -1.0}, "settle_s must be >= 0, got -1.0"),
    ({"settle_s": None}, "settle_s must be a finite number, got None"),
    ({"window_s": 2.0, "settle_s": 2.0}, "settle_s must be in [0, window_s = 2), got 2"),
])
def test_a_reward_window_read_from_the_worlds_settings_is_checked(fields, problem):
    with pytest.raises(ValueError, match=re.escape(problem)):
        RewardConfig(**fields)


def test_a_displacement_that_overflows_gives_an_infinite_reward_and_keeps_the_next_window_s_start():
    meter = RewardMeter(RewardConfig(window_s=2.0), DT)
    rewards = feed(meter, lambda t: (1e200 if round(t / DT) == 100 else 0.03 * t, 0.0), 2 * 100 + 1)
    assert [r.window for _, r in rewards] == [0, 1]
    assert all(r.reward_m_s == math.inf for _, r in rewards)  # 0 → 1e200 → 6 m


def test_a_control_period_given_as_an_integer_still_ends_windows_at_a_float_time_a_reward_message_carries():
    from bus.schema import Reward

    meter = RewardMeter(RewardConfig(window_s=2, settle_s=0), control_period_s=1)  # a hand-written world.json's
    [(_, reward)] = feed(meter, lambda t: (t, 0.0), 3)
    Reward(reward.window, reward.t_end_s, reward.reward_m_s, dropped=0).encode()


def test_served_settings_whose_window_the_modules_would_count_otherwise_are_named():
    """A world written by hand serves its own settings: a controller.ticks_per_window that is
    not reward.window_s in control periods went unnoticed, and the modules' windows and the
    broadcaster's rewards drifted apart."""
    from launch.config import RunConfig
    from launch.distributed import world_spec
    from world_sim.morphology import load_morphology

    served = world_spec(RunConfig(duration_s=10.0), load_morphology("type1"))["serve"]
    controller = served["controller"]
    meter = RewardMeter(RewardConfig(**served["reward"]), controller["control_period_s"])
    assert meter.windows_disagree(controller) is None
    del controller["ticks_per_window"]  # the broadcaster needs none: a world serving it alone
    assert meter.windows_disagree(controller) is None
    controller["ticks_per_window"] = 100
    assert meter.windows_disagree(controller) == (
        "controller.ticks_per_window is 100, but reward.window_s 2.5 s is 125 control periods of 0.02 s: the modules "
        "would count windows otherwise than the broadcaster")
