"""Contact restitution (paper §4: 0.5): a single module dropped on flat ground."""

from __future__ import annotations

import mujoco
import numpy as np

from world_sim.morphology import parse_morphology
from world_sim.world import World, WorldConfig


def drop(height_m: float) -> tuple[float, float]:
    """Impact and rebound vertical COM speeds (m/s) of one module dropped from height_m."""
    world = World(parse_morphology({"modules": [{"id": "solo"}]}, "solo.json"), WorldConfig(settle_s=0.0))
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
    assert leave > first, "never bounced off"
    assert world.warnings() == {}
    return -vz[first - 1], vz[leave]


def test_restitution_about_one_half():
    impact, rebound = drop(0.3)
    assert abs(impact - np.sqrt(2 * 9.81 * 0.3)) < 0.1  # free fall from 0.3 m (+5 mm clearance)
    ratio = rebound / impact
    assert 0.3 <= ratio <= 0.7, f"rebound/impact = {ratio:.3f}"
