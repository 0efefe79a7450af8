"""A connection's rotation turns the second module about the first connector's normal, and so
gives the same robot whichever of the two modules the robot is built from (its root)."""

from __future__ import annotations

import numpy as np
import pytest

from world_sim.model_builder import place_bodies
from world_sim.morphology import parse_morphology


def relative_pose(root: str, rotation: int, connectors: list[str]) -> np.ndarray:
    """B's inner_a frame in A's inner_a frame (4×4), the robot built from ``root``."""
    document = {"name": "pair", "root": root, "modules": [{"id": "A"}, {"id": "B"}],
                "connections": [{"connectors": connectors, "rotation": rotation}]}
    world = place_bodies(parse_morphology(document)).world

    def homogeneous(body):
        r, p = world[body]
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = r, p
        return t

    return np.linalg.inv(homogeneous(("A", "inner_a"))) @ homogeneous(("B", "inner_a"))


@pytest.mark.parametrize("rotation", [0, 1, 2, 3])
@pytest.mark.parametrize("connectors", [["A.b.end", "B.a.end"], ["A.a.left", "B.b.end"]])
def test_the_root_does_not_change_the_robot(rotation, connectors):
    np.testing.assert_allclose(relative_pose("A", rotation, connectors), relative_pose("B", rotation, connectors),
                               atol=1e-12)


def test_rotations_differ():
    poses = [relative_pose("A", rotation, ["A.b.end", "B.a.end"]) for rotation in range(4)]
    assert all(not np.allclose(poses[i], poses[j]) for i in range(4) for j in range(i + 1, 4))


def test_only_the_two_spheres_at_a_connection_are_kept_from_colliding():
    """Plugged side by side (a.left to a.right), the two modules lie parallel and their b
    spheres touch too, but the outer joints move those against each other: they must collide."""
    from world_sim.model_builder import excluded_pairs
    from world_sim.module_geometry import half_of

    document = {"name": "pair", "root": "A", "modules": [{"id": "A"}, {"id": "B"}],
                "connections": [{"connectors": ["A.a.left", "B.a.right"], "rotation": 0}]}
    pairs = excluded_pairs("A", "B", place_bodies(parse_morphology(document)))
    assert {(half_of(x[1]), half_of(y[1])) for x, y in pairs} == {("a", "a")}
