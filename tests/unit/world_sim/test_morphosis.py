"""Modules attached to and detached from a running robot: the edited model is the model of
the new morphology, the state is carried over, the reported centre of mass does not jump."""

from __future__ import annotations

import pickle

import mujoco
import numpy as np
import pytest

from world_sim.morphology import MorphologyError, load_morphology, parse_morphology
from world_sim.morphosis import Change, change_event
from world_sim.terrain import Terrain
from world_sim.world import LIFT_TOLERANCE_M, World, WorldConfig

TYPE1 = load_morphology("type1")
PLUS = TYPE1.with_attached("extra", "spine.a.left")


def walk(world: World, ticks: int, start: int = 0) -> dict[str, float]:
    """Swing every servo; returns each module's largest joint angle (rad)."""
    largest = dict.fromkeys(world.module_ids, 0.0)
    for k in range(start, start + ticks):
        for i, m in enumerate(world.module_ids):
            world.set_targets(m, (0.6 * np.sin(0.15 * k + i),) * 3)
        world.step()
        for m in world.module_ids:
            largest[m] = max(largest[m], float(np.abs(world.joint_angles(m)).max()))
    return largest


def by_name(model: mujoco.MjModel) -> dict:
    """Every element's physical parameters, keyed by name (element order may differ)."""
    def names(obj, n):
        return [mujoco.mj_id2name(model, obj, i) for i in range(n)]

    bodies = names(mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    return {
        "bodies": {b: (model.body_mass[i], tuple(model.body_inertia[i]), tuple(model.body_ipos[i]),
                       bodies[model.body_parentid[i]]) for i, b in enumerate(bodies) if i > 0},
        "body_frames": {b: np.round(np.r_[model.body_pos[i], model.body_quat[i]], 9).tolist()
                        for i, b in enumerate(bodies) if i > 0 and model.body_parentid[i] > 0},
        "geoms": {g: (model.geom_size[i][0], tuple(model.geom_friction[i]), tuple(model.geom_solref[i]),
                      model.geom_contype[i], model.geom_conaffinity[i])
                  for i, g in enumerate(names(mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)) if g},
        "joints": {j: (tuple(np.round(model.jnt_axis[i], 12)), model.dof_armature[model.jnt_dofadr[i]])
                   for i, j in enumerate(names(mujoco.mjtObj.mjOBJ_JOINT, model.njnt))},
        "actuators": {a: (tuple(model.actuator_gainprm[i][:3]), tuple(model.actuator_forcerange[i]))
                      for i, a in enumerate(names(mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu))},
        "locks": set(names(mujoco.mjtObj.mjOBJ_EQUALITY, model.neq)),
        "excludes": {frozenset((bodies[s >> 16], bodies[s & 0xFFFF])) for s in model.exclude_signature},
    }


def numbers(value) -> list:
    """The numbers of a by_name value, in order; its names as they are."""
    if isinstance(value, (tuple, list)):
        return [n for item in value for n in numbers(item)]
    return [value if isinstance(value, str) else float(value)]


@pytest.fixture(scope="module")
def attached():
    world = World(TYPE1)
    walk(world, 60)
    before = {"com": world.com_xy(), "angles": {m: world.joint_angles(m) for m in world.module_ids},
              "root": world.data.qpos[:7].copy(), "time": world.data.time}
    world.attach(PLUS, "extra")
    return world, before


def test_the_edited_model_is_the_model_of_the_new_morphology(attached):
    world, _ = attached
    assert by_name(world.model) == by_name(World(PLUS).model)
    assert world.module_ids == PLUS.module_ids and len(world.targets) == 18


def test_attaching_keeps_the_state_and_the_centre_of_mass(attached):
    world, before = attached
    assert world.com_xy() == pytest.approx(before["com"], abs=1e-12)
    level = [0, 1, 3, 4, 5, 6]  # the root's pose but its height: the new module would reach into the ground
    assert np.array_equal(world.data.qpos[level], before["root"][level]) and world.data.time == before["time"]
    assert world.data.qpos[2] > before["root"][2]
    for m, angles in before["angles"].items():
        assert np.array_equal(world.joint_angles(m), angles), m
    assert np.array_equal(world.joint_angles("extra"), np.zeros(3))


def test_the_attached_module_is_driven_and_the_robot_stays_healthy(attached):
    world, _ = attached
    clone = pickle.loads(pickle.dumps(world))  # a run's saved state may hold an edited robot
    largest = walk(clone, 100, start=60)
    assert clone.warnings() == {} and clone.is_finite()
    assert largest["extra"] > 0.4
    assert np.abs(clone.joint_speeds("extra")).max() <= clone.config.physics.max_speed_rad_s + 1e-9


def test_a_module_plugged_in_towards_the_ground_lifts_the_robot_instead_of_flinging_it():
    """With the spine's central joint at 0.8 rad the free side face of the half it turned
    (a.left or b.right: which half turns is the physics' choice) points down: the new module
    would reach about 8 cm into the ground. The robot is lifted out and drops."""
    world = World(TYPE1)
    for _ in range(100):
        world.set_targets("spine", (0.0, 0.8, 0.0))
        world.step()
    height = world.data.qpos[2]
    plugged = []
    for face in ("spine.a.left", "spine.b.right"):
        candidate = pickle.loads(pickle.dumps(world))
        candidate.attach(TYPE1.with_attached("extra", face), "extra")
        plugged.append(candidate)
    world = max(plugged, key=lambda candidate: candidate.data.qpos[2])
    assert world.data.qpos[2] - height > 0.06
    assert world.ground_penetration_m("extra") < 1e-9
    for _ in range(100):
        world.set_targets("spine", (0.0, 0.8, 0.0))
        world.step()
        assert world.root_up_z() > 0.5 and world.posture_change() is None
    assert world.warnings() == {} and world.is_finite()


@pytest.mark.parametrize("amplitude_m, face", [(0.075, "left.a.back"), (0.15, "hind.a.back")])
def test_a_module_plugged_into_a_hill_is_lifted_out_of_it_too(amplitude_m, face):
    """A hull sunk deep into a height field reports only part of its depth (about 5 of 23 cm
    at hind.a.back on the 0.15 m terrain): one lift by it leaves the module in the hill."""
    world = World(TYPE1, WorldConfig(terrain=Terrain(amplitude_m=amplitude_m)))
    world.attach(TYPE1.with_attached("x", face), "x")
    assert world.ground_penetration_m("x") <= LIFT_TOLERANCE_M
    for _ in range(50):
        world.step()
    assert world.warnings() == {} and world.is_finite()


def test_detaching_takes_the_module_away_and_keeps_the_rest():
    world = World(PLUS)
    walk(world, 60)
    com, spine = world.com_xy(), world.joint_angles("spine")
    world.lock_module("right")
    smaller = PLUS.without("left")
    world.detach(smaller, "left")
    assert by_name(world.model) == by_name(World(smaller).model)
    assert world.com_xy() == pytest.approx(com, abs=1e-12)
    assert np.array_equal(world.joint_angles("spine"), spine)
    assert world.locking[world._slot["right"]].all(), "its lock carried over (it locks at the next step)"
    assert not (world.locked | world.locking)[world._slot["extra"]].any()
    walk(world, 100, start=60)
    assert world.warnings() == {} and world.is_finite()
    assert np.abs(world.joint_angles("right")).max() < 0.02  # still locked, at its initial angles


def test_a_module_attached_detached_and_attached_again_leaves_the_model_of_its_morphology():
    """Its detach left the meshes its attach had copied in under its id: the second attach
    then failed on their names ("repeated name 'extra/hemisphere_inner_a' in mesh")."""
    world = World(TYPE1)
    for _ in range(2):
        world.attach(PLUS, "extra")
        walk(world, 20)
        world.detach(TYPE1, "extra")
    world.attach(PLUS, "extra")
    edited, fresh = by_name(world.model), by_name(World(PLUS).model)
    # Each edit starts from the MJCF that MuJoCo wrote of the one before, whose numbers have 6
    # significant digits: after the first edit, masses and inertias agree to those only.
    assert edited.keys() == fresh.keys()
    for part, elements in edited.items():
        assert (sorted(elements) if isinstance(elements, set) else elements.keys()) == (
            sorted(fresh[part]) if isinstance(elements, set) else fresh[part].keys()), part
        if isinstance(elements, dict):
            for name, value in elements.items():
                assert numbers(value) == pytest.approx(numbers(fresh[part][name]), rel=1e-5, abs=1e-9), (part, name)
    assert world.model.nmesh == 2 * World(TYPE1).model.nmesh, "one copy of its four hemispheres' meshes"
    walk(world, 20)
    assert world.warnings() == {} and world.is_finite()


def test_a_morphology_that_is_not_one_module_more_or_less_is_refused():
    world = World(TYPE1)
    with pytest.raises(ValueError, match="must be this robot plus 'other'"):
        world.attach(PLUS, "other")
    with pytest.raises(ValueError, match="must be this robot without 'left'"):
        world.detach(PLUS, "left")


@pytest.mark.parametrize("edit, message", [
    (lambda: TYPE1.with_attached("left", "spine.a.left"), r"^type1, attaching left to spine\.a\.left: duplicate module id 'left'$"),
    (lambda: TYPE1.with_attached("extra", "spine.b.left"), r"^type1, attaching extra to spine\.b\.left: connector spine\.b\.left is already used by connections\[\d\] \(module 'left'\)$"),
    (lambda: TYPE1.with_attached("extra", "spine.a.top"), r"^type1, attaching extra to spine\.a\.top: unknown connector 'spine\.a\.top'"),
    (lambda: TYPE1.with_attached("extra", "ghost.a.end"), r"^type1, attaching extra to ghost\.a\.end: unknown module 'ghost'$"),
    (lambda: TYPE1.without("spine"), "the root module carries the robot"),
    (lambda: TYPE1.without("ghost"), "detaching ghost: no such module"),
    # A change after another names the robot as the first left it (it read "type1, detaching left, detaching left").
    (lambda: TYPE1.without("left").without("left"), r"^type1 without left, detaching left: no such module$"),
    (lambda: TYPE1.with_attached("extra", "spine.a.left").with_attached("extra", "spine.b.front"),
     r"^type1 with extra attached to spine\.a\.left, attaching extra to spine\.b\.front: duplicate module id 'extra'$"),
    (lambda: load_morphology("chain:3").without("m1"), "only a module with one connection"),
])
def test_impossible_edits_say_why(edit, message):
    with pytest.raises(MorphologyError, match=message):
        edit()


@pytest.mark.parametrize("change, message", [
    (lambda: Change("atach", "extra", 100, "spine.a.left"), r"^a change's kind must be one of attach, detach, got 'atach'$"),
    (lambda: Change("detach", "left", 100, "spine.a.left"), "an attachment needs a parent connector and a detachment none"),
    (lambda: Change("attach", "extra", 100), "an attachment needs a parent connector and a detachment none"),
], ids=["misspelt-kind", "detach-with-parent", "attach-without-parent"])
def test_a_change_of_an_unknown_kind_or_with_the_wrong_parent_is_refused(change, message):
    """A misspelt kind would otherwise be taken for a detachment (apply's else), and a
    parent given to a detachment would be silently dropped: the command was not what was meant."""
    with pytest.raises(ValueError, match=message):
        change()


def test_an_attached_module_plugs_in_unrotated_as_a_file_with_rotation_0_would_have_it():
    """--attach gives no rotation: the robot it makes is the one a morphology file describes
    with that connection written with rotation 0, so a run can be reproduced from a file."""
    attached = Change("attach", "extra", 100, "spine.a.left").apply(TYPE1)
    document = TYPE1.to_dict()
    document["modules"].append({"id": "extra", "pose": [0, 0, 0]})
    document["connections"].append({"connectors": ["spine.a.left", "extra.a.end"], "rotation": 0})
    assert attached.to_dict() == parse_morphology(document, "type1_plus_extra.json").to_dict()


def test_an_attachments_event_names_its_parent_and_a_detachments_none():
    """events.jsonl's module_attached has module, tick, neighbours and parent; module_detached
    has no parent field (docs/wire.md): a reader tells the two apart by it."""
    attach = Change("attach", "extra", 100, "spine.a.left")
    assert change_event(attach, PLUS) == {"module": "extra", "tick": 100, "neighbours": PLUS.neighbours(),
                                          "parent": "spine.a.left"}
    detach = Change("detach", "extra", 200)
    assert change_event(detach, TYPE1) == {"module": "extra", "tick": 200, "neighbours": TYPE1.neighbours()}
