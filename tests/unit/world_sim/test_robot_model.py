"""The shipped morphologies compile and stand; module, joint, mass and actuator facts."""

from __future__ import annotations

import json
from importlib import resources

import mujoco
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from world_sim.model_builder import PhysicsConfig
from world_sim import module_geometry as geo
from world_sim.module_geometry import MODULE_MASS_KG
from world_sim.morphology import load_morphology
from world_sim.terrain import GROUND_GEOM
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


def test_each_hemisphere_has_a_solid_hemispheres_inertia_about_its_pole(standing):
    """2/5·m·r² about its pole (the axis of its half's outer joint), 83/320·m·r² across it."""
    _, world, _ = standing
    model = world.model
    m_r2 = MODULE_MASS_KG / 4 * geo.SPHERE_RADIUS_M**2
    for body in range(1, model.nbody):
        hemisphere = model.body(body).name.split("/")[-1]
        principal = np.zeros(9)
        mujoco.mju_quat2Mat(principal, model.body_iquat[body])
        tensor = principal.reshape(3, 3) @ np.diag(model.body_inertia[body]) @ principal.reshape(3, 3).T
        pole = geo.hemisphere_pole(hemisphere)
        assert pole @ tensor @ pole == pytest.approx(2 / 5 * m_r2, rel=1e-6), model.body(body).name
        across = np.cross(pole, [1.0, 0.0, 0.0])
        across /= np.linalg.norm(across)
        assert across @ tensor @ across == pytest.approx(83 / 320 * m_r2, rel=1e-6), model.body(body).name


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
        [name] = kwargs
        with pytest.raises(ValueError, match=rf"^{name} (\([^)]*\) )?must"):
            PhysicsConfig(**kwargs)
    with pytest.raises(ValueError, match=r"^control_period_s \(0.003 s\) must be a whole number of physics steps, timestep_s \(0.002 s\)$"):
        WorldConfig(control_period_s=0.003)  # not a whole number of 2 ms steps
    for settle_s in (float("nan"), float("inf"), 1e300, -1.0):  # 1e300: years of physics before tick 0
        with pytest.raises(ValueError, match=r"settle_s must be in \[0, 600\] s"):
            WorldConfig(settle_s=settle_s)


def _sphere_centre(data: mujoco.MjData, body: int) -> np.ndarray:
    """World position of the centre of the sphere a hemisphere body belongs to."""
    half = geo.half_of(data.model.body(body).name)
    return data.xpos[body] + data.xmat[body].reshape(3, 3) @ geo.CENTRE[half]


def _sphere_pairs(model: mujoco.MjModel, excluded: bool) -> set[frozenset[str]]:
    """Cross-module pairs of hemisphere bodies, excluded from collision or not, each with
    whether their spheres touch."""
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
            gap = np.linalg.norm(_sphere_centre(data, b) - _sphere_centre(data, c)) - 2 * geo.SPHERE_RADIUS_M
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


def _ground_contact_sides(world: World) -> list[float]:
    """For each contact of the robot with the ground: how far (m) the contact point lies on
    its own hemisphere's side of the split plane (negative: on the other hemisphere's side)."""
    model, data = world.model, world.data
    ground = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, GROUND_GEOM)
    sides = []
    for contact in data.contact[:data.ncon]:
        if ground not in (contact.geom1, contact.geom2):
            continue
        body = model.geom_bodyid[contact.geom2 if contact.geom1 == ground else contact.geom1]
        hemisphere = model.body(body).name.split("/")[1]
        in_body = data.xmat[body].reshape(3, 3).T @ (contact.pos - data.xpos[body])
        sides.append(float((in_body - geo.CENTRE[geo.half_of(hemisphere)]) @ geo.hemisphere_pole(hemisphere)))
    return sides


def test_the_ground_touches_the_hemisphere_that_is_there(standing):
    """Lying flat, the robots rest on hemispheres, each contact on the hemisphere whose side
    of the split it is on (a sphere carried whole by the outer hemisphere made an outer joint
    spin an inner hemisphere's ground contact like a wheel)."""
    name, world, _ = standing
    sides = _ground_contact_sides(world)
    assert len(sides) >= 4, f"{name}: {len(sides)} ground contacts"
    assert min(sides) > -1e-4, f"{name}: a contact {-min(sides) * 1000:.1f} mm on the wrong hemisphere"


def test_a_module_on_its_inner_hemispheres_does_not_roll_on_its_outer_joints():
    """A lone module lying flat rests on its inner hemispheres; its outer hemispheres turning
    about their own axes move nothing that touches the ground, so the module stays put. (With
    each sphere carried whole by its outer hemisphere, they drove it 0.40 m in these 5 s.)"""
    world = World(load_morphology("chain:1"))
    module = world.module_ids[0]
    for _ in range(50):
        world.step()
    start = np.array(world.com_xy())
    for tick in range(250):
        angle_rad = 2.0 * tick * world.config.control_period_s  # 2 rad/s, under the servo's top speed
        world.set_targets(module, [angle_rad, 0.0, angle_rad])
        world.step()
    assert world.joint_angles(module)[[0, 2]] == pytest.approx([9.9, 9.9], abs=0.1)
    assert np.linalg.norm(np.array(world.com_xy()) - start) < 0.01
    assert world.warnings() == {}


@pytest.mark.parametrize("half", ["a", "b"])
def test_the_two_hemispheres_of_a_sphere_split_it_at_the_outer_joints_plane(half):
    """Each hull point is on the sphere and on its hemisphere's side of the plane normal to the
    outer joint's axis, and the two rims lie in that plane, so together they make the sphere."""
    for body, sign in ((f"outer_{half}", 1.0), (f"inner_{half}", -1.0)):
        points = geo.hemisphere_vertices(body) - geo.CENTRE[half]
        np.testing.assert_allclose(np.linalg.norm(points, axis=1), geo.SPHERE_RADIUS_M, rtol=1e-12)
        height = sign * points @ geo.DIAGONAL[half]
        assert height.min() > -1e-12
        assert np.sum(np.abs(height) < 1e-12) == geo.HEMISPHERE_SEGMENTS  # the rim
        assert height.max() == pytest.approx(geo.SPHERE_RADIUS_M)  # the pole
        facets = ConvexHull(points).equations  # unit outward normal n, offset o: n·p + o = 0
        curved = sign * facets[:, :3] @ geo.DIAGONAL[half] > -0.99
        assert geo.SPHERE_RADIUS_M + facets[curved, 3].max() < 0.00093  # facets' depth inside the sphere


@pytest.mark.parametrize("name", ["chain:20", "legged:4", "type2"])
def test_no_posture_reaches_past_reach_m(name):
    """The terrain keeps the robot's root at least reach_m from the height field's edge, so
    no posture may reach further. Lattice postures (every joint a whole step) with two module
    poses alternating along the modules: a chain's that coils ((0, -1, -1), (1, 1, -1): chain:20
    reaches 3.38 m, past the 3.27 m of the old estimate), then 300 random pairs."""
    import dataclasses
    import itertools

    from world_sim.model_builder import place_bodies, reach_m, sphere_centres

    morphology = load_morphology(name)
    bound = reach_m(morphology)
    steps = list(itertools.product(range(-3, 4), repeat=3))
    rng = np.random.default_rng(0)
    pairs = [((0, -1, -1), (1, 1, -1))] + [(steps[i], steps[j]) for i, j in rng.integers(len(steps), size=(300, 2))]
    farthest = 0.0
    for first, second in pairs:
        posed = dataclasses.replace(morphology, modules=tuple(
            dataclasses.replace(m, pose=(first, second)[i % 2]) for i, m in enumerate(morphology.modules)))
        centres = sphere_centres(place_bodies(posed)).values()  # from the root body's origin
        farthest = max(farthest, max(float(np.linalg.norm(c)) for c in centres) + geo.SPHERE_RADIUS_M)
    assert farthest <= bound + 1e-9
