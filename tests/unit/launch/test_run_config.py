"""RunConfig and the settings it holds refuse values read back from a config.json that no run
could have had, with a ValueError naming the field (render and branch read them back)."""

from __future__ import annotations

import re

import pytest

from launch.config import Morphosis, RunConfig
from module_agent.cpg import CpgConfig
from module_agent.learners import SpsaConfig
from world_sim.model_builder import PhysicsConfig
from world_sim.terrain import Terrain


@pytest.mark.parametrize("duration_s", [0, -1.0, float("inf"), 10 ** 400])
def test_a_duration_that_is_no_positive_finite_number_is_refused(duration_s):
    with pytest.raises(ValueError, match="duration_s must be > 0"):
        RunConfig(duration_s=duration_s)


@pytest.mark.parametrize("amplitude_m", [-0.1, float("nan"), 10 ** 400])
def test_a_terrain_amplitude_that_is_no_finite_number_at_least_0_is_refused(amplitude_m):
    with pytest.raises(ValueError, match="amplitude_m must be >= 0"):
        Terrain(amplitude_m)


@pytest.mark.parametrize("settings, problem", [
    (lambda: CpgConfig(frequency_hz=10 ** 400), "frequency_hz must be a finite number, got 1000"),
    (lambda: CpgConfig(gamma=float("inf")), "gamma must be a finite number, got inf"),
    (lambda: CpgConfig(w_motor_clock=True), "w_motor_clock must be a finite number, got True"),
    (lambda: PhysicsConfig(friction=float("nan")), "friction must be a finite number, got nan"),
    (lambda: PhysicsConfig(restitution=False), "restitution must be a finite number, got False"),
    (lambda: PhysicsConfig(torque_at_max_speed_nm="3"), "torque_at_max_speed_nm must be a finite number, got '3'"),
    (lambda: SpsaConfig(gain_a=10 ** 400), "gain_a must be a finite number"),
    (lambda: Terrain(0.1, wavenumber_rad_m=float("inf")), "wavenumber_rad_m must be > 0"),
    (lambda: Terrain(0.1, samples_per_period=100.5), "samples_per_period must be an integer >= 8, got 100.5"),
    (lambda: Terrain(0.1, periods=2000), "periods × samples_per_period must be below 10001"),
])
def test_settings_that_are_no_finite_numbers_or_out_of_shape_are_refused_naming_the_field(settings, problem):
    with pytest.raises(ValueError, match=re.escape(problem)):
        settings()


@pytest.mark.parametrize("time_s, iteration", [(1e-9, 1), (5.0, 1), (5.01, 2)])
def test_a_module_is_plugged_in_at_the_first_iteration_start_after_its_time_never_at_tick_0(time_s, iteration):
    """Tick 0 is the robot as its file has it; the zenoh world only applies changes after a tick."""
    config = RunConfig(duration_s=20.0)
    ticks_per_iteration = round(5.0 / config.control_period_s)
    assert config.morphosis_tick(Morphosis.parse_attach(f"extra:spine.a.left@{time_s}")) == iteration * ticks_per_iteration


@pytest.mark.parametrize("time_s, window", [(5.0, 2), (5.000000001, 3), (4.99, 2), (0.0, 0)])
def test_learning_freezes_from_the_first_window_at_or_after_the_failures_tick(time_s, window):
    """A failure a hair after a window's start falls on that window's second tick: freezing
    from that window on would freeze the learners a tick before the failure."""
    from launch.config import Failure

    config = RunConfig(duration_s=20.0, failures=(Failure("left", time_s),), freeze_on_fail=True)
    assert config.freeze_at_window == window
    assert window * config.ticks_per_window >= config.failure_tick(config.failures[0])


def test_changes_are_made_in_the_order_of_their_times_whatever_the_order_they_are_given_in():
    """A RunConfig built in code need not list its morphosis by time (the command line sorts its
    options): the robot after each change must be built in the order the changes are made."""
    from world_sim.morphology import load_morphology

    config = RunConfig(duration_s=30.0, morphosis=(Morphosis("detach", "left", 20.0),
                                                   Morphosis("attach", "tail", 9.5, "extra.b.end"),
                                                   Morphosis("attach", "extra", 9.0, "spine.a.left")))
    made = config.changes(load_morphology("type1"))
    # tail and extra take effect at one iteration start, in the order of their times (README)
    assert [(change.kind, change.module, change.tick) for change, _ in made] \
        == [("attach", "extra", 500), ("attach", "tail", 500), ("detach", "left", 1000)]
    assert "left" in made[1][1].module_ids and "left" not in made[2][1].module_ids
    at_once = RunConfig(duration_s=30.0, morphosis=(Morphosis("detach", "left", 10.0),
                                                    Morphosis("attach", "extra", 10.0, "spine.a.left")))
    assert [change.kind for change in at_once.morphosis] == ["attach", "detach"]  # attachments first at equal times
