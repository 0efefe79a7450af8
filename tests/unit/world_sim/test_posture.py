"""The world notices when the robot turns over (a fall scores as a fast window) and rights itself."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest

from launch.config import WINDOWS_PER_ITERATION, RunConfig
from launch.inproc import run_inproc
from launch.recorder import RunRecorder
from world_sim.morphology import load_morphology
from world_sim.world import World


@pytest.fixture(scope="module")
def type1():
    return load_morphology("type1")


def turn_about_x(world: World, angle_rad: float) -> None:
    """Rotate the whole robot about the world x axis and lift it clear of the ground."""
    turn = np.array([math.cos(angle_rad / 2), math.sin(angle_rad / 2), 0.0, 0.0])
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, turn, world.data.qpos[3:7].copy())
    world.data.qpos[3:7] = quat
    world.data.qpos[2] += 0.3
    world.data.qvel[:] = 0.0


def test_an_upright_robot_is_upright(type1):
    world = World(type1)
    assert world.root_up_z() == pytest.approx(1.0, abs=0.05)
    for _ in range(50):
        world.step()
        assert world.posture_change() is None


def test_turning_over_and_back_is_reported_once_each(type1):
    world = World(type1)
    turn_about_x(world, math.pi)
    world.step()
    assert world.root_up_z() < -0.9
    assert world.posture_change() == ("turned_over", {"up_z": round(world.root_up_z(), 3)})
    for _ in range(20):
        world.step()
        assert world.posture_change() is None
    turn_about_x(world, math.pi)
    world.step()
    assert world.posture_change() == ("righted", {"up_z": round(world.root_up_z(), 3)})


def test_a_robot_rocking_on_its_side_does_not_flap(type1):
    """Only crossing -0.9 turns it over and only crossing +0.9 rights it: a robot rocking
    about up_z = 0, or half way over and back, reports nothing (posed, not simulated, so
    that it does not fall back upright first)."""
    world = World(type1)
    start = world.data.qpos[3:7].copy()
    reported = []
    for degrees in [60, 120, 87, 93, 87, 93, 150, 170, 120, 87, 93, 60, 30, 10, 93]:
        turn = np.array([math.cos(math.radians(degrees) / 2), math.sin(math.radians(degrees) / 2), 0.0, 0.0])
        mujoco.mju_mulQuat(world.data.qpos[3:7], turn, start)
        mujoco.mj_kinematics(world.model, world.data)
        change = world.posture_change()
        reported.append((degrees, change and change[0]))
    assert [r for r in reported if r[1]] == [(170, "turned_over"), (10, "righted")], reported


def test_the_in_process_run_records_the_turn(type1, tmp_path):
    config = RunConfig(robot="type1", duration_s=5.0)
    world = World(type1, config.world)
    turn_about_x(world, math.pi)
    recorder = RunRecorder(tmp_path, config.to_dict(), WINDOWS_PER_ITERATION, config.reward.measured_s)
    run_inproc(config, type1, recorder, world=world)
    recorder.close()
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    turns = [e for e in events if e["event"] in ("turned_over", "righted")]
    assert turns[0]["event"] == "turned_over" and turns[0]["t_s"] == pytest.approx(config.control_period_s)
    assert turns[0]["up_z"] < -0.5
