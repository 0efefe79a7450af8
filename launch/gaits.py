"""Gait classes from the learned phases of the legs' hip motors (trot, pace, bound, other)."""

from __future__ import annotations

import functools
import json
import math

import numpy as np

from module_agent.cpg import PHASE_RANGE_RAD

GAIT_TOLERANCE_RAD = math.pi / 4
CORNERS = (("FR", -math.pi / 4), ("FL", math.pi / 4), ("HL", 3 * math.pi / 4), ("HR", -3 * math.pi / 4))
"""The legs of a rectangular quadruped, counter-clockwise seen from above, x forward, y left."""

GAIT_PAIRS = {
    "trot": (("FL", "HR"), ("FR", "HL")),
    "pace": (("FL", "HL"), ("FR", "HR")),
    "bound": (("FL", "FR"), ("HL", "HR")),
}
"""A gait: both pairs in phase, the two pairs in antiphase."""
HIP_PHASE_INDEX = 1
"""θ index of phase_m1, the phase of motor 1 (outer joint A). Every leg of the shipped robots
is attached by its half A's end connector, so motor 1 swings the whole leg."""


def wrap(angle: float) -> float:
    """Angle in [−π, π)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def hip_phase_rad(theta: np.ndarray) -> float:
    """Phase of a leg's swing relative to its module's clock (rad). The clock→motor coupling
    settles motor 1 at the clock phase − θ_cm, θ_cm = −π + 2π·phase_m1 (scaled). All clocks
    are coupled in phase (φ = 0), so these phases compare across legs."""
    low, high = PHASE_RANGE_RAD
    return wrap(-(low + (high - low) * float(theta[HIP_PHASE_INDEX])))


def _circular_mean(a: float, b: float) -> float:
    return math.atan2(math.sin(a) + math.sin(b), math.cos(a) + math.cos(b))


def classify_gait(phases: dict[str, float], tolerance_rad: float = GAIT_TOLERANCE_RAD) -> str:
    """trot, pace, bound or other from the hip phases of the legs FL, FR, HL, HR (rad): the
    gait whose two pairs each swing in phase (within tolerance) and against each other in
    antiphase (within tolerance); "other" when none does."""
    for gait, (first, second) in GAIT_PAIRS.items():
        in_phase = all(abs(wrap(phases[a] - phases[b])) <= tolerance_rad for a, b in (first, second))
        between = wrap(_circular_mean(*(phases[x] for x in first)) - _circular_mean(*(phases[x] for x in second)))
        if in_phase and abs(between) >= math.pi - tolerance_rad:
            return gait
    return "other"


@functools.lru_cache(maxsize=None)
def leg_places(robot: str, document_json: str | None = None) -> dict[str, str] | None:
    """FL, FR, HL, HR -> leg module of a robot, or None unless it has exactly four legs
    (modules with one neighbour). The robot is the morphology document a run recorded (its
    JSON text), or for a run that recorded none, or one this version cannot read, its name
    (type1, type2 or a morphology file) as that file is now. Each leg's place is read off
    its spheres' zero-posture position around the robot's centre, in the root module's frame
    (x along the spine, front = +x): the legs in counter-clockwise order go to FR, FL, HL, HR
    in the rotation with the smallest summed angular error (ties: the first of the order)."""
    from world_sim.model_builder import place_bodies, sphere_centres
    from world_sim.morphology import MorphologyError, load_morphology, parse_morphology

    try:
        morphology = parse_morphology(json.loads(document_json), robot) if document_json is not None else None
    except MorphologyError:
        morphology = None
    try:
        morphology = load_morphology(robot) if morphology is None else morphology
    except (MorphologyError, OSError):
        return None
    neighbours = morphology.neighbours()
    legs = [m for m in morphology.module_ids if len(neighbours[m]) == 1]
    if len(legs) != 4:
        return None
    centres = sphere_centres(place_bodies(morphology))
    middle = np.mean(list(centres.values()), axis=0)
    angle = {}
    for leg in legs:
        position = np.mean([c for (m, _), c in centres.items() if m == leg], axis=0) - middle
        angle[leg] = math.atan2(position[1], position[0])
    ccw = sorted(legs, key=lambda m: angle[m])
    start = min(range(4), key=lambda shift: sum(abs(wrap(angle[ccw[(i + shift) % 4]] - a))
                                                 for i, (_, a) in enumerate(_ccw_corners())))
    return {place: ccw[(i + start) % 4] for i, (place, _) in enumerate(_ccw_corners())}


def _ccw_corners() -> list[tuple[str, float]]:
    return sorted(CORNERS, key=lambda c: c[1])


def gait_of(robot: str, theta: dict[str, np.ndarray], locked: frozenset[str] = frozenset(),
            document_json: str | None = None) -> tuple[str, dict[str, float]]:
    """The class of a final gait (θ per module, scaled) and its hip phases relative to FL
    ("n/a" for robots without four legs, or with a leg among the ``locked`` modules: its θ
    still has a phase, but its hip does not swing); the robot as leg_places takes it."""
    legs = leg_places(robot, document_json)
    if legs is None or not all(m in theta for m in legs.values()) or locked & set(legs.values()):
        return "n/a", {}
    phases = {place: hip_phase_rad(theta[module]) for place, module in legs.items()}
    relative = {place: wrap(p - phases["FL"]) for place, p in phases.items()}
    return classify_gait(phases), relative
