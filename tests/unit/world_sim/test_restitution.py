"""Contact restitution (paper §4: 0.5): a single module dropped on flat ground.

The bounce is ODE's (the paper's simulator's): given at impacts faster than
PhysicsConfig.bounce_speed_m_s, on a critically damped contact spring."""

from __future__ import annotations

import mujoco
import numpy as np

from world_sim.model_builder import PhysicsConfig
from world_sim.morphology import parse_morphology
from world_sim.world import World, WorldConfig


def drop(height_m: float, physics: PhysicsConfig = PhysicsConfig()) -> tuple[float, float]:
    """Impact and rebound vertical COM speeds (m/s) of one module dropped from height_m;
    the rebound is NaN if the module never leaves the ground again."""
    world = World(parse_morphology({"modules": [{"id": "solo"}]}, "solo.json"),
                  WorldConfig(settle_s=0.0, physics=physics))
    model, data = world.model, world.data
    data.qpos[2] += height_m
    mujoco.mj_forward(model, data)
    assert data.ncon == 0
    vz, contacts = [], []
    for _ in range(round(0.6 / model.opt.timestep)):
        world._run_physics(1)
        mujoco.mj_subtreeVel(model, data)
        vz.append(float(data.subtree_linvel[1][2]))  # body 1: the root hemisphere, whole robot
        contacts.append(data.ncon)
    vz, contacts = np.array(vz), np.array(contacts)
    first = int(np.argmax(contacts > 0))
    assert first > 0, "never hit the ground"
    leave = first + int(np.argmax(contacts[first:] == 0))
    assert world.warnings() == {}
    return -vz[first - 1], vz[leave] if leave > first else float("nan")


def test_restitution_about_one_half():
    impact, rebound = drop(0.3)
    assert abs(impact - np.sqrt(2 * 9.81 * 0.3)) < 0.1  # free fall from 0.3 m (+5 mm clearance)
    ratio = rebound / impact
    assert 0.4 <= ratio <= 0.6, f"rebound/impact = {ratio:.3f}"


def test_rebound_follows_the_restitution():
    impact, rebound = drop(0.3, PhysicsConfig(restitution=0.25))
    assert 0.15 <= rebound / impact <= 0.3


def test_no_bounce_without_restitution_or_below_the_bounce_speed():
    """The critically damped contact spring alone does not throw the module back up."""
    for physics in (PhysicsConfig(restitution=0.0), PhysicsConfig(bounce_speed_m_s=5.0)):
        impact, rebound = drop(0.3, physics)
        assert impact < 5.0
        assert np.isnan(rebound) or rebound / impact < 0.1, f"{physics}: rebound/impact = {rebound / impact:.3f}"


def test_mujoco_spring_restitution_as_documented():
    """PhysicsConfig's docstring: MuJoCo's own restitution of 0.5, an underdamped contact spring,
    is restitution=0 with contact_dampratio=0.215."""
    impact, rebound = drop(0.3, PhysicsConfig(restitution=0.0, contact_dampratio=0.215))
    assert 0.4 <= rebound / impact <= 0.7
