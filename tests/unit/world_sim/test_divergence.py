"""A simulation that blows up (MuJoCo resets it to the start pose) stops the run instead of
producing rewards from a robot teleported home."""

from __future__ import annotations

import numpy as np
import pytest

from world_sim.morphology import load_morphology
from world_sim.world import SimulationDiverged, World


@pytest.mark.parametrize("state", ["qpos", "qvel", "qacc_warmstart"])
def test_a_state_gone_bad_raises_simulation_diverged(state):
    """MuJoCo checks positions, speeds and accelerations, each with its own warning; a NaN in
    any of them (the warm start seeds the constraint solver, so the acceleration goes bad) resets the
    simulation, and the world must notice each."""
    world = World(load_morphology("type1"))
    world.step()
    getattr(world.data, state)[7] = np.nan
    with pytest.raises(SimulationDiverged, match="diverged"):
        world.step()


def test_a_healthy_step_does_not_raise():
    world = World(load_morphology("type1"))
    for _ in range(50):
        world.step()
    assert np.isfinite(world.data.qpos).all()


def test_a_set_point_gone_bad_raises_simulation_diverged():
    """MuJoCo zeroes every servo's command for a step with a NaN control, and the robot would
    go limp without a word: the world stops instead."""
    world = World(load_morphology("type1"))
    world.step()
    world.set_targets("front", [np.nan, 0.0, 0.0])
    with pytest.raises(SimulationDiverged, match=r"diverged \(NaN/Inf control\)"):
        world.step()
