"""Build the MuJoCo model (MJCF) of a robot from its morphology.

Every module contributes four hemisphere bodies joined by its three hinge joints. The
attached module hangs off the parent hemisphere that carries the connector, so the
kinematic tree follows the physical connections. Collision: each hemisphere body collides
as its own solid hemisphere (a convex mesh), so the ground touches the hemisphere that is
really there and an outer joint cannot spin the ground contact of an inner hemisphere like
a wheel; parts of one module do not collide with each other, nor do the hemispheres of the
two spheres that touch where two modules are plugged together; all other pairs do, so a leg
can hit the module it hangs on.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from bus.validate import non_negative, positive, require
from world_sim import module_geometry as geo
from world_sim.morphology import Morphology, MorphologyError
from world_sim.terrain import Terrain

ROBOT_GROUP = 1
OUTER_RGBA = ".85 .55 .2 1"
INNER_RGBA = ".95 .95 .9 1"


@dataclass(frozen=True)
class PhysicsConfig:
    """Physical constants of the simulation (SI units).

    timestep_s: MuJoCo step. torque_limit_nm / max_speed_rad_s: servo limits (paper §4).
    torque_at_max_speed_nm: the torque a servo can still drive with at max_speed_rad_s; the
    limit falls linearly from torque_limit_nm at rest to it, like a DC motor's torque–speed
    line (None: torque_limit_nm, the full torque at any speed). Braking torque is not reduced.
    position_gain_1_s: servo's position loop, commanded speed per radian of error (1/s).
    velocity_gain_nm_s: servo's velocity loop (N·m per rad/s). friction: sliding friction
    coefficient. restitution: ratio of rebound to impact speed (the paper's 0.5), applied as
    ODE applies it (the paper's Webots runs on ODE): a contact whose surfaces approach faster
    than bounce_speed_m_s (Webots' default 0.01 m/s) is sent back at restitution times its
    speed within one step (world._bounce_at_impacts); 0 turns it off.
    contact_timeconst_s / contact_dampratio: time constant and damping ratio of the contact's
    spring (MuJoCo's solref), critically damped so that a standing foot does not ring.
    MuJoCo's own restitution, an underdamped spring, is restitution=0 with
    contact_dampratio=0.215 for a nominal 0.5 (a dropped module rebounds at 0.44–0.64 of its
    impact speed; docs/tuning.md, "ODE's bounce", has both measured).
    armature_kg_m2 / damping_nm_s: reflected rotor inertia and viscous
    friction of each servo (the spec gives neither; the armature was chosen on held-out
    seeds, see docs/tuning.md, "Rotor inertia chosen again after the hemispheres' inertia").
    """

    timestep_s: float = 0.002
    torque_limit_nm: float = 5.0
    max_speed_rad_s: float = 2.62
    torque_at_max_speed_nm: float | None = None
    position_gain_1_s: float = 20.0
    velocity_gain_nm_s: float = 2.0
    friction: float = 1.0
    restitution: float = 0.5
    bounce_speed_m_s: float = 0.01
    contact_timeconst_s: float = 0.01
    contact_dampratio: float = 1.0
    armature_kg_m2: float = 0.0008
    damping_nm_s: float = 0.02
    module_mass_kg: float = geo.MODULE_MASS_KG

    def __post_init__(self) -> None:
        # friction 0 too: MuJoCo's pyramidal cone then has no sides, and a Type 1 run diverged at 2.2 s
        require(self, ("timestep_s", "torque_limit_nm", "max_speed_rad_s", "position_gain_1_s", "velocity_gain_nm_s",
                       "contact_timeconst_s", "contact_dampratio", "module_mass_kg", "friction"), positive, "> 0")
        require(self, ("bounce_speed_m_s", "armature_kg_m2", "damping_nm_s"), non_negative, ">= 0")
        if self.torque_at_max_speed_nm is not None:
            require(self, ("torque_at_max_speed_nm",), lambda torque: 0 <= torque <= self.torque_limit_nm,
                    f"in [0, torque_limit_nm = {self.torque_limit_nm}]")
        require(self, ("restitution",), lambda restitution: 0 <= restitution < 1, "in [0, 1)")
        if self.contact_timeconst_s < 2 * self.timestep_s:
            raise ValueError(f"contact_timeconst_s ({self.contact_timeconst_s} s) must be at least 2 * timestep_s "
                             f"({self.timestep_s} s)")

    @property
    def drive_torque_at_max_speed_nm(self) -> float:
        """The torque a servo can drive with at max_speed_rad_s (N·m)."""
        return self.torque_limit_nm if self.torque_at_max_speed_nm is None else self.torque_at_max_speed_nm


@dataclass
class Placement:
    """Zero-posture pose of each hemisphere body in the robot's root frame."""

    world: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    parent: dict[tuple[str, str], tuple[str, str] | None] = field(default_factory=dict)
    order: list[tuple[str, str]] = field(default_factory=list)


def _frame(normal: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    return np.column_stack([normal, tangent, np.cross(normal, tangent)])


def place_bodies(morphology: Morphology) -> Placement:
    """Lay the modules out face to face in their zero posture (no physics)."""
    placement = Placement()
    module_frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for module_id, connection in morphology.tree():
        local = geo.body_transforms(morphology.module(module_id).pose)
        if connection is None:
            module_frames[module_id] = (np.eye(3), np.zeros(3))
            anchor, parent_body = "inner_a", None
        else:
            # Turning the second module by the rotation about the first connector's normal is
            # turning the first by it about the second's, so it applies alike either way round.
            mine, theirs = (connection.second, connection.first)
            if mine[0] != module_id:
                mine, theirs = connection.first, connection.second
            parent_id, parent_conn = theirs
            parent_body = (parent_id, geo.connector_body(parent_conn))
            rp, pp = placement.world[parent_body]
            n_p = rp @ geo.connector_normal(parent_conn)
            t_p = geo.rotation(n_p, connection.rotation * math.pi / 2) @ (rp @ geo.connector_tangent(parent_conn))
            c_p = rp @ geo.connector_position(parent_conn) + pp
            anchor = geo.connector_body(mine[1])
            n_c, t_c = geo.connector_normal(mine[1]), geo.connector_tangent(mine[1])
            r_body = _frame(-n_p, t_p) @ _frame(n_c, t_c).T
            p_body = c_p - r_body @ geo.connector_position(mine[1])
            r_local, p_local = local[anchor]
            r_module = r_body @ r_local.T
            module_frames[module_id] = (r_module, p_body - r_module @ p_local)
        r_m, p_m = module_frames[module_id]
        for body in geo.BODIES:
            r_b, p_b = local[body]
            placement.world[(module_id, body)] = (r_m @ r_b, r_m @ p_b + p_m)
        # Hemispheres of this module hang off the anchor along the chain.
        placement.parent[(module_id, anchor)] = parent_body
        placement.order.append((module_id, anchor))
        index = geo.BODIES.index(anchor)
        for step in (-1, 1):
            previous, i = anchor, index + step
            while 0 <= i < len(geo.BODIES):
                placement.parent[(module_id, geo.BODIES[i])] = (module_id, previous)
                placement.order.append((module_id, geo.BODIES[i]))
                previous, i = geo.BODIES[i], i + step
    return placement


def anchor_body(placement: Placement, module_id: str) -> tuple[str, str]:
    """The (module, hemisphere) body by which a module (not the root) hangs off its parent module."""
    return next(k for k in placement.order if k[0] == module_id and placement.parent[k] is not None
                and placement.parent[k][0] != module_id)


def sphere_centres(placement: Placement) -> dict[tuple[str, str], np.ndarray]:
    """(module, half) -> sphere centre in the root frame at zero posture."""
    return {
        (module_id, geo.half_of(body)): rotation @ geo.CENTRE[geo.half_of(body)] + position
        for (module_id, body), (rotation, position) in placement.world.items()
        if body.startswith("outer")
    }


def reach_m(morphology: Morphology) -> float:
    """How far (m) any part of the robot can reach from its root body, in any posture. Whatever
    the joints' angles, a module's two sphere centres stay one sphere diameter apart, and so do
    those of two connected halves; so a sphere n such steps from the root's half a is within
    n diameters of that half's centre."""
    def sphere(end: tuple[str, str]) -> tuple[str, str]:  # (module, connector) -> (module, half)
        return end[0], geo.half_of(geo.connector_body(end[1]))

    links: dict[tuple[str, str], list[tuple[str, str]]] = {}
    for module_id in morphology.module_ids:
        links[(module_id, "a")], links[(module_id, "b")] = [(module_id, "b")], [(module_id, "a")]
    for c in morphology.connections:
        links[sphere(c.first)].append(sphere(c.second))
        links[sphere(c.second)].append(sphere(c.first))
    start = (morphology.root, "a")
    steps, queue = {start: 0}, deque([start])
    while queue:
        here = queue.popleft()
        for there in links[here]:
            if there not in steps:
                steps[there] = steps[here] + 1
                queue.append(there)
    root_origin = geo.body_transforms(morphology.module(morphology.root).pose)["inner_a"][1]
    return (float(np.linalg.norm(root_origin - geo.CENTRE["a"])) + max(steps.values()) * 2 * geo.SPHERE_RADIUS_M
            + geo.SPHERE_RADIUS_M)


def check_overlaps(morphology: Morphology, placement: Placement) -> None:
    """MorphologyError if two half-module spheres interpenetrate in the zero posture."""
    centres = sorted(sphere_centres(placement).items())
    limit = 2 * geo.SPHERE_RADIUS_M - 1e-6
    for i, (key_i, c_i) in enumerate(centres):
        for key_j, c_j in centres[i + 1:]:
            if float(np.linalg.norm(c_i - c_j)) < limit:
                raise MorphologyError(
                    f"{morphology.source}: modules: {key_i[0]} (half {key_i[1]}) and {key_j[0]} "
                    f"(half {key_j[1]}) overlap in the zero posture"
                )


def _vec(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _quat(r: np.ndarray) -> str:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r).flatten())
    return _vec(q)


def joint_name(module_id: str, joint: str) -> str:
    return f"{module_id}/{joint}"


def body_name(module_id: str, body: str) -> str:
    return f"{module_id}/{body}"


def lock_name(module_id: str, joint: str) -> str:
    """The equality constraint that locks a joint of a failed module."""
    return f"{module_id}/lock:{joint}"


def bare_name(_module_id: str, name: str) -> str:
    """Names inside one module's own MJCF fragment: MuJoCo adds the "module/" prefix when
    the fragment is attached to a robot (see ``module_fragment``)."""
    return name


def hemisphere_inertia(body: str, mass_kg: float) -> list[float]:
    """A solid hemisphere's inertia about its centre of mass in its body's frame (kg·m², as
    MJCF's fullinertia: xx, yy, zz, xy, xz, yz): 2/5·m·r² about its axis of symmetry (the
    pole, the axis of its half's outer joint) and 83/320·m·r² about any axis across it."""
    pole = geo.hemisphere_pole(body)
    across, along = 83 / 320 * mass_kg * geo.SPHERE_RADIUS_M**2, 2 / 5 * mass_kg * geo.SPHERE_RADIUS_M**2
    tensor = across * np.eye(3) + (along - across) * np.outer(pole, pole)
    return [tensor[0, 0], tensor[1, 1], tensor[2, 2], tensor[0, 1], tensor[0, 2], tensor[1, 2]]


def _body_xml(key, placement: Placement, physics: PhysicsConfig, children: dict, name=body_name) -> str:
    """A body and its subtree; ``name(module, element)`` names every element."""
    module_id, body = key
    parent = placement.parent[key]
    r_w, p_w = placement.world[key]
    if parent is None:
        r_rel, p_rel = r_w, p_w
    else:
        r_pw, p_pw = placement.world[parent]
        r_rel, p_rel = r_pw.T @ r_w, r_pw.T @ (p_w - p_pw)
    mass = physics.module_mass_kg / 4
    lines = [f'<body name="{name(module_id, body)}" pos="{_vec(p_rel)}" quat="{_quat(r_rel)}">']
    if parent is None:
        lines.append('<freejoint name="root"/>')
    elif parent[0] == module_id:
        canonical = (parent[1], body) if (parent[1], body) in geo.JOINT_BETWEEN else (body, parent[1])
        joint = geo.JOINT_BETWEEN[canonical]
        axis = geo.JOINT_AXIS[joint] * (1.0 if canonical == (parent[1], body) else -1.0)
        lines.append(
            f'<joint name="{name(module_id, joint)}" type="hinge" pos="{_vec(geo.JOINT_CENTRE[joint])}" '
            f'axis="{_vec(axis)}" armature="{physics.armature_kg_m2}" damping="{physics.damping_nm_s}"/>'
        )
    lines.append(
        f'<inertial pos="{_vec(geo.hemisphere_com(body))}" mass="{mass:.9g}" '
        f'fullinertia="{_vec(hemisphere_inertia(body, mass))}"/>'
    )
    colour = OUTER_RGBA if body.startswith("outer") else INNER_RGBA
    lines.append(f'<geom name="{name(module_id, hemisphere_geom(body))}" class="hemisphere" mesh="{hemisphere_geom(body)}" rgba="{colour}"/>')
    for child in children.get(key, []):
        lines.append(_body_xml(child, placement, physics, children, name))
    lines.append("</body>")
    return "\n".join(lines)


def _servo_xml(module_id: str, physics: PhysicsConfig, name=body_name) -> tuple[list[str], list[str]]:
    """The module's three servos (velocity actuators) and their lock constraints."""
    actuators, equalities = [], []
    for joint in geo.JOINTS:
        j = name(module_id, joint)
        actuators.append(
            f'<velocity name="{j}" joint="{j}" kv="{physics.velocity_gain_nm_s}" forcelimited="true" '
            f'forcerange="{-physics.torque_limit_nm} {physics.torque_limit_nm}" ctrllimited="true" '
            f'ctrlrange="{-physics.max_speed_rad_s} {physics.max_speed_rad_s}"/>'
        )
        # The lock must hold rigidly under load: the stiffest stable constraint
        # (time constant 2 physics steps) instead of MuJoCo's default 0.02 s.
        equalities.append(
            f'<joint name="{name(module_id, "lock:" + joint)}" joint1="{j}" polycoef="0 0 0 0 0" '
            f'solref="{2 * physics.timestep_s:.9g} 1" active="false"/>'
        )
    return actuators, equalities


def _plugged_halves(a: str, b: str, placement: Placement) -> tuple[str, str]:
    """The halves of modules a and b whose spheres touch where they plug together (only those:
    other spheres of the two may lie side by side, but move against each other)."""
    for (module, body), parent in placement.parent.items():
        if parent is not None and module != parent[0] and {module, parent[0]} == {a, b}:
            halves = {module: geo.half_of(body), parent[0]: geo.half_of(parent[1])}
            return halves[a], halves[b]
    raise ValueError(f"modules {a} and {b} are not plugged together")


def excluded_pairs(a: str, b: str, placement: Placement) -> list[tuple[tuple[str, str], tuple[str, str]]]:
    """Body pairs that must not collide, each once: within one module (a == b) every pair;
    across two plugged-together modules, the hemispheres of the two spheres that touch at
    the connection (rigidly, so they would always be in contact). A body and its parent body
    never collide in MuJoCo anyway."""
    touching = _plugged_halves(a, b, placement) if a != b else None
    pairs = []
    for x in geo.BODIES:
        for y in geo.BODIES:
            wanted = x < y if a == b else (geo.half_of(x), geo.half_of(y)) == touching
            if wanted and placement.parent.get((b, y)) != (a, x) and placement.parent.get((a, x)) != (b, y):
                pairs.append(((a, x), (b, y)))
    return pairs


def hemisphere_geom(body: str) -> str:
    """Name of a hemisphere body's collision geom, and of its mesh (the same in every module)."""
    return f"hemisphere_{body}"


def _hemisphere_meshes_xml() -> str:
    return "".join(f'<mesh name="{hemisphere_geom(body)}" vertex="{" ".join(_vec(p) for p in geo.hemisphere_vertices(body))}"/>'
                   for body in geo.BODIES)


def _defaults_xml(physics: PhysicsConfig) -> str:
    return f"""<default>
    <geom friction="{physics.friction} 0.005 0.0001" solref="{physics.contact_timeconst_s} {physics.contact_dampratio:.6g}"/>
    <default class="hemisphere"><geom type="mesh" group="{ROBOT_GROUP}"/></default>
  </default>"""


def module_fragment(morphology: Morphology, module_id: str, physics: PhysicsConfig = PhysicsConfig()) -> mujoco.MjSpec:
    """One module of ``morphology`` (plugged in by one connector, nothing plugged into it) as
    its own MjSpec, with bare names: its four bodies posed relative to the parent hemisphere
    it plugs into, its servos, locks and internal collision exclusions. Attaching it to the
    robot's spec with the prefix "module/" gives the elements the names build_robot gives them."""
    placement = place_bodies(morphology)
    check_overlaps(morphology, placement)
    children: dict = {}
    for key in placement.order:
        children.setdefault(placement.parent[key], []).append(key)
    anchor = anchor_body(placement, module_id)
    actuators, equalities = _servo_xml(module_id, physics, bare_name)
    excludes = [f'<exclude body1="{x[1]}" body2="{y[1]}"/>' for x, y in excluded_pairs(module_id, module_id, placement)]
    return mujoco.MjSpec.from_string(f"""<mujoco>
  <compiler angle="radian" autolimits="true"/>
  <asset>{_hemisphere_meshes_xml()}</asset>
  {_defaults_xml(physics)}
  <worldbody>{_body_xml(anchor, placement, physics, children, bare_name)}</worldbody>
  <contact>{"".join(excludes)}</contact>
  <equality>{"".join(equalities)}</equality>
  <actuator>{"".join(actuators)}</actuator>
</mujoco>""")


@dataclass(frozen=True)
class RobotModel:
    """A compiled robot: the MJCF text and the names needed to drive it."""

    morphology: Morphology
    terrain: Terrain
    xml: str

    def spec(self) -> mujoco.MjSpec:
        """The model as an editable MjSpec (compiles to the same model as the XML)."""
        return mujoco.MjSpec.from_string(self.xml)

    def compile(self, spec: mujoco.MjSpec | None = None) -> mujoco.MjModel:
        return self.with_terrain((spec or self.spec()).compile())

    def with_terrain(self, model: mujoco.MjModel) -> mujoco.MjModel:
        """The model with the terrain's heights filled in (MJCF only sizes the height field)."""
        if not self.terrain.flat:
            model.hfield_data[:] = self.terrain.elevation()
        return model


def build_robot(morphology: Morphology, terrain: Terrain, physics: PhysicsConfig = PhysicsConfig()) -> RobotModel:
    """MJCF for the robot standing in its zero posture just above the terrain at the origin."""
    placement = place_bodies(morphology)
    check_overlaps(morphology, placement)
    children: dict = {}
    for key in placement.order:
        children.setdefault(placement.parent[key], []).append(key)
    root_key = children[None][0]

    centres = sphere_centres(placement)
    clearance = 0.005
    lift = max(terrain.max_height_near(c[0], c[1], geo.SPHERE_RADIUS_M) + geo.SPHERE_RADIUS_M - c[2] for c in centres.values())
    up = np.array([0.0, 0.0, lift + clearance])
    placement.world = {key: (r, p + up) for key, (r, p) in placement.world.items()}
    robot_xml = _body_xml(root_key, placement, physics, children)

    excludes = []
    modules = morphology.module_ids
    neighbours = morphology.neighbours()
    for i, a in enumerate(modules):
        for b in modules[i:]:
            if a == b or b in neighbours[a]:
                excludes += [f'<exclude body1="{body_name(*x)}" body2="{body_name(*y)}"/>'
                             for x, y in excluded_pairs(a, b, placement)]
    actuators = []
    equalities = []
    for m in modules:
        servos, locks = _servo_xml(m, physics)
        actuators += servos
        equalities += locks

    xml = f"""<mujoco model={quoteattr(morphology.name)}>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics.timestep_s}" integrator="implicitfast"/>
  <size memory="20M"/>
  <visual><global offwidth="1280" offheight="720"/></visual>
  <asset>
    {_hemisphere_meshes_xml()}
    {terrain.asset_xml()}
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".3 .4 .5" width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  {_defaults_xml(physics)}
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    {terrain.geom_xml()}
    {robot_xml}
  </worldbody>
  <contact>
    {chr(10).join(excludes)}
  </contact>
  <equality>
    {chr(10).join(equalities)}
  </equality>
  <actuator>
    {chr(10).join(actuators)}
  </actuator>
</mujoco>
"""
    return RobotModel(morphology=morphology, terrain=terrain, xml=xml)
