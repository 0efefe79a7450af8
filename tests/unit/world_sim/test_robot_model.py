"""The shipped morphologies compile and stand; module, joint, mass and actuator facts."""

from __future__ import annotations

import json
from importlib import resources

import mujoco
import numpy as np
import pytest

from world_sim.model_builder import PhysicsConfig
from world_sim.module_geometry import MODULE_MASS_KG
from world_sim.morphology import load_morphology
from world_sim.world import World, WorldConfig, total_mass_kg

SHIPPED = {"type1": 5, "type2": 6, "type2star": 6}


@pytest.fixture(scope="module", params=sorted(SHIPPED))
def standing(request):
    """A shipped robot after 3 s of zero set-points, with its COM heights along the way."""
    world = World(load_morphology(request.param))
    heights = []
    for _ in range(150):
        world.step()
        heights.append(world.com()[2])
    return request.param, world, np.array(heights)


def test_robot_settles_without_warnings(standing):
    """Both robots lie flat on their spheres: the COM rests about one sphere radius up."""
    name, world, heights = standing
    assert world.warnings() == {}
    assert world.is_finite()
    assert heights.min() > 0.05, f"{name}: COM sank to {heights.min():.3f} m"
    assert heights.max() < 0.08, f"{name}: COM at {heights.max():.3f} m, not lying flat"
    # Standing still: the last second barely moves.
    assert np.ptp(heights[-50:]) < 0.005
    assert world.sim_time_s == pytest.approx(3.0)


def test_counts_mass_and_actuators(standing):
    name, world, _ = standing
    n = SHIPPED[name]
    model = world.model
    assert len(world.module_ids) == n
    hinges = int(np.sum(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE))
    assert hinges == 3 * n
    assert int(np.sum(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)) == 1
    assert model.nu == 3 * n
    assert model.body_mass[0] == 0.0  # the world body
    assert float(np.sum(model.body_mass)) == pytest.approx(n * 0.975, abs=1e-9)
    assert total_mass_kg(world) == pytest.approx(n * MODULE_MASS_KG, abs=1e-9)
    np.testing.assert_allclose(model.actuator_forcerange, np.tile([-5.0, 5.0], (model.nu, 1)))
    np.testing.assert_allclose(model.actuator_ctrlrange, np.tile([-2.62, 2.62], (model.nu, 1)))
    assert np.all(model.actuator_forcelimited == 1) and np.all(model.actuator_ctrllimited == 1)
    # Every actuator drives a hinge of the robot, each hinge exactly once.
    driven = model.actuator_trnid[:, 0]
    assert len(set(driven.tolist())) == model.nu
    assert np.all(model.jnt_type[driven] == mujoco.mjtJoint.mjJNT_HINGE)


def test_friction_is_one(standing):
    _, world, _ = standing
    np.testing.assert_allclose(world.model.geom_friction[:, 0], 1.0)


def test_type1_neighbour_graph():
    graph = load_morphology("type1").neighbours()
    assert graph["spine"] == ["front", "hind", "left", "right"]
    for leg in ("front", "hind", "left", "right"):
        assert graph[leg] == ["spine"]


def test_type2_neighbour_graph_matches_file():
    morphology = load_morphology("type2")
    graph = morphology.neighbours()
    assert graph == {
        "spine_hind": ["hl", "hr", "spine_fore"],
        "spine_fore": ["fl", "fr", "spine_hind"],
        "fl": ["spine_fore"],
        "fr": ["spine_fore"],
        "hl": ["spine_hind"],
        "hr": ["spine_hind"],
    }
    # And it is what the file says, read independently.
    data = json.loads(resources.files("world_sim.morphologies").joinpath("type2.json").read_text())
    from_file = {m["id"]: set() for m in data["modules"]}
    for c in data["connections"]:
        a, b = (ref.split(".")[0] for ref in c["connectors"])
        from_file[a].add(b)
        from_file[b].add(a)
    assert graph == {m: sorted(n) for m, n in from_file.items()}


def test_connectors_of_type1_spine():
    assert load_morphology("type1").connectors_of("spine") == {
        "a.end": "hind", "a.right": "right", "b.end": "front", "b.left": "left",
    }


def test_physics_config_rejects_bad_values():
    for kwargs in ({"timestep_s": 0.0}, {"restitution": 1.0}, {"friction": -1.0}, {"contact_timeconst_s": 0.001}):
        with pytest.raises(ValueError):
            PhysicsConfig(**kwargs)
    with pytest.raises(ValueError):
        WorldConfig(control_period_s=0.003)  # not a whole number of 2 ms steps


def _sphere_pairs(model: mujoco.MjModel, excluded: bool) -> set[frozenset[str]]:
    """Cross-module pairs of collision-sphere bodies, excluded from collision or not."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    excludes = {frozenset((s >> 16, s & 0xFFFF)) for s in model.exclude_signature}
    geoms = [g for g in range(model.ngeom) if model.geom_contype[g] and model.geom_bodyid[g]]
    pairs = set()
    for i, g in enumerate(geoms):
        for h in geoms[i + 1:]:
            b, c = model.geom_bodyid[g], model.geom_bodyid[h]
            names = frozenset((model.body(b).name, model.body(c).name))
            if len({name.split("/")[0] for name in names}) == 1:
                continue
            gap = np.linalg.norm(data.geom_xpos[g] - data.geom_xpos[h]) - model.geom_size[g][0] - model.geom_size[h][0]
            is_excluded = frozenset((b, c)) in excludes or model.body_parentid[b] == c or model.body_parentid[c] == b
            if is_excluded == excluded:
                pairs.add((names, bool(gap < 1e-6)))
    return pairs


@pytest.mark.parametrize("name", ["type1", "type2", "chain:5", "legged:2"])
def test_only_touching_spheres_of_connected_modules_do_not_collide(name):
    """Where two modules plug together their spheres touch for good: that pair must not
    collide (whatever the modules' ids, which once decided it); every other pair of parts
    of different modules collides, so a leg can hit its spine."""
    model = World(load_morphology(name)).model
    assert {names for names, touching in _sphere_pairs(model, excluded=False) if touching} == set()
    assert all(touching for _, touching in _sphere_pairs(model, excluded=True))
    assert len(_sphere_pairs(model, excluded=False)) > 0
