"""Geometry of one Roombots module in its own frame (README's "The robots").

Module frame: x is the long axis from half A to half B, y is "left", z is "front".
A module is two spheres of radius HALF_UNIT_M / 2 whose centres sit at x = ∓HALF_UNIT_M / 2.
Each sphere is an outer and an inner hemisphere, split by the plane normal to the
half-module cube's body diagonal D_A or D_B (54.7° from the long axis). The kinematic
chain is outer_a –(outer joint A, axis D_A)– inner_a –(central joint, axis x)–
inner_b –(outer joint B, axis D_B)– outer_b.

Each half has five connector faces (end, left, right, front, back); a face belongs to the
hemisphere on whose side of the split plane its normal points.
"""

from __future__ import annotations

import math

import numpy as np

HALF_UNIT_M = 0.11
"""Distance between the two sphere centres; one lattice unit (m)."""
SPHERE_RADIUS_M = HALF_UNIT_M / 2
MODULE_MASS_KG = 0.975

BODIES = ("outer_a", "inner_a", "inner_b", "outer_b")
"""Hemisphere bodies in chain order."""
JOINTS = ("outer_a", "central", "outer_b")
"""The three servos, in the order of the module's three motor oscillators."""
JOINT_BETWEEN = {("inner_a", "outer_a"): "outer_a", ("inner_a", "inner_b"): "central", ("inner_b", "outer_b"): "outer_b"}
"""(canonical parent, child) -> joint; the joint angle turns the child relative to the parent."""
FACES = ("end", "left", "right", "front", "back")
LATTICE_STEP_RAD = {"outer_a": 2 * math.pi / 3, "central": math.pi / 2, "outer_b": 2 * math.pi / 3}
"""Joint turns that map the module onto the lattice again (a pose is counted in these)."""

CENTRE = {"a": np.array([-HALF_UNIT_M / 2, 0.0, 0.0]), "b": np.array([HALF_UNIT_M / 2, 0.0, 0.0])}
DIAGONAL = {"a": np.array([-1.0, 1.0, 1.0]) / math.sqrt(3), "b": np.array([1.0, 1.0, 1.0]) / math.sqrt(3)}
JOINT_AXIS = {"outer_a": DIAGONAL["a"], "central": np.array([1.0, 0.0, 0.0]), "outer_b": DIAGONAL["b"]}
JOINT_CENTRE = {"outer_a": CENTRE["a"], "central": np.zeros(3), "outer_b": CENTRE["b"]}

_FACE_NORMAL = {
    "left": np.array([0.0, 1.0, 0.0]),
    "right": np.array([0.0, -1.0, 0.0]),
    "front": np.array([0.0, 0.0, 1.0]),
    "back": np.array([0.0, 0.0, -1.0]),
}


def connector_name(half: str, face: str) -> str:
    return f"{half}.{face}"


CONNECTORS = tuple(connector_name(h, f) for h in "ab" for f in FACES)


def parse_connector(name: str) -> tuple[str, str]:
    """'a.left' -> ('a', 'left'); ValueError for anything else."""
    half, _, face = name.partition(".")
    if half not in ("a", "b") or face not in FACES:
        raise ValueError(f"unknown connector {name!r}; connectors are {', '.join(CONNECTORS)}")
    return half, face


def connector_normal(name: str) -> np.ndarray:
    """Outward unit normal of a connector face, module frame."""
    half, face = parse_connector(name)
    if face == "end":
        return np.array([-1.0, 0.0, 0.0]) if half == "a" else np.array([1.0, 0.0, 0.0])
    return _FACE_NORMAL[face].copy()


def connector_position(name: str) -> np.ndarray:
    """Centre of a connector face, module frame (m)."""
    half, _ = parse_connector(name)
    return CENTRE[half] + SPHERE_RADIUS_M * connector_normal(name)


def connector_tangent(name: str) -> np.ndarray:
    """Reference direction in the face plane; attachment rotations are counted from it."""
    _, face = parse_connector(name)
    return np.array([1.0, 0.0, 0.0]) if face in ("front", "back") else np.array([0.0, 0.0, 1.0])


def connector_body(name: str) -> str:
    """The hemisphere body that carries a connector."""
    half, _ = parse_connector(name)
    outer = float(connector_normal(name) @ DIAGONAL[half]) > 0
    return f"{'outer' if outer else 'inner'}_{half}"


def rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * (k @ k)


def body_transforms(pose_steps: tuple[int, int, int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Pose of each hemisphere body's frame in the module frame (anchored on inner_a).

    pose_steps: lattice steps of (outer_a, central, outer_b). Returns body -> (R, p) such
    that a point q in the body's frame is R q + p in the module frame.
    """
    angles = {j: LATTICE_STEP_RAD[j] * s for j, s in zip(JOINTS, pose_steps)}

    def about(joint: str) -> tuple[np.ndarray, np.ndarray]:
        r = rotation(JOINT_AXIS[joint], angles[joint])
        c = JOINT_CENTRE[joint]
        return r, c - r @ c

    r_a, p_a = about("outer_a")
    r_c, p_c = about("central")
    r_b, p_b = about("outer_b")
    return {
        "inner_a": (np.eye(3), np.zeros(3)),
        "outer_a": (r_a, p_a),
        "inner_b": (r_c, p_c),
        "outer_b": (r_c @ r_b, r_c @ p_b + p_c),
    }


def half_of(body: str) -> str:
    """The half ("a" or "b") a hemisphere body belongs to."""
    return body[-1]


HEMISPHERE_RINGS = 6
HEMISPHERE_SEGMENTS = 24
"""Tessellation of a hemisphere's collision hull: rings from pole to rim, points per ring
(15° apart both ways). Its facets lie at most 0.93 mm inside the sphere."""


def hemisphere_pole(body: str) -> np.ndarray:
    """Unit vector (module frame) from the sphere's centre to the hemisphere body's pole: along
    its half's diagonal for the outer hemisphere, against it for the inner one."""
    return DIAGONAL[half_of(body)] * (1.0 if body.startswith("outer") else -1.0)


def hemisphere_vertices(body: str) -> np.ndarray:
    """Points (module frame, m) whose convex hull is the hemisphere body's solid: the half of
    its sphere on its side of the split plane, pole, rings and the rim on the plane itself."""
    pole = hemisphere_pole(body)
    u = np.cross(pole, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(pole, u)
    directions = [pole]
    for ring in range(1, HEMISPHERE_RINGS + 1):
        polar = (math.pi / 2) * ring / HEMISPHERE_RINGS
        for segment in range(HEMISPHERE_SEGMENTS):
            azimuth = 2 * math.pi * segment / HEMISPHERE_SEGMENTS
            directions.append(math.cos(polar) * pole + math.sin(polar) * (math.cos(azimuth) * u + math.sin(azimuth) * v))
    return CENTRE[half_of(body)] + SPHERE_RADIUS_M * np.array(directions)


def hemisphere_com(body: str) -> np.ndarray:
    """Centre of mass of a solid hemisphere body in its own frame (3r/8 from the centre)."""
    return CENTRE[half_of(body)] + (3 * SPHERE_RADIUS_M / 8) * hemisphere_pole(body)
