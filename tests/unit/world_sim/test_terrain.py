"""Rough terrain (paper §5.2): the formula, the MuJoCo height field and recentring."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from world_sim.model_builder import PhysicsConfig
from world_sim.module_geometry import SPHERE_RADIUS_M
from world_sim.morphology import load_morphology
from world_sim.world import World, WorldConfig
from world_sim.terrain import Terrain

GROUND_GROUP_ONLY = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # robot geoms are groups 1-2


def ground_height(world: World, x: float, y: float) -> float:
    """Height of the ground geom under (x, y), found by a ray cast straight down."""
    geom = np.zeros(1, dtype=np.int32)
    top = 1.0
    distance = mujoco.mj_ray(
        world.model, world.data, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]), GROUND_GROUP_ONLY, 1, -1, geom
    )
    assert distance >= 0, f"ray at ({x}, {y}) hit nothing"
    assert mujoco.mj_id2name(world.model, mujoco.mjtObj.mjOBJ_GEOM, int(geom[0])) == "ground"
    return top - distance


@pytest.fixture(scope="module")
def rough_world():
    return World(load_morphology("type1"), WorldConfig(terrain=Terrain(amplitude_m=0.15), settle_s=0.2))


def test_height_formula():
    terrain = Terrain(amplitude_m=0.15)
    a, b = 0.15, 2.5
    points = [(0.0, 0.0), (math.pi / 5, 0.0), (-math.pi / 5, 0.0), (0.3, 0.7), (-1.1, 2.4), (2.0, -0.4)]
    for x, y in points:
        assert terrain.height(x, y) == pytest.approx(a * math.cos(b * y) * math.sin(b * x), abs=1e-15)
    assert terrain.height(math.pi / 5, 0.0) == pytest.approx(0.15)  # the crest: sin(π/2)
    xs, ys = np.meshgrid(np.linspace(-2, 2, 7), np.linspace(-1, 3, 5))
    np.testing.assert_allclose(terrain.height(xs, ys), a * np.cos(b * ys) * np.sin(b * xs), atol=1e-15)
    assert Terrain().flat and np.all(Terrain().height(xs, ys) == 0.0)


def test_height_field_matches_formula(rough_world):
    terrain = rough_world.config.terrain
    rng = np.random.default_rng(0)
    limit = 0.95 * terrain.half_width_m
    errors = []
    for x, y in rng.uniform(-limit, limit, size=(100, 2)):
        errors.append(ground_height(rough_world, x, y) - float(terrain.height(x, y)))
    # Crests and troughs as well.
    p = terrain.period_m
    for x, y in ((p / 4, 0.0), (-p / 4, 0.0), (p / 4, p / 2), (0.0, 0.0)):
        errors.append(ground_height(rough_world, x, y) - float(terrain.height(x, y)))
    assert np.abs(errors).max() < 0.003, f"max height-field error {np.abs(errors).max() * 1000:.2f} mm"


def test_recentre_shift_is_whole_periods_and_keeps_the_ground(rough_world):
    terrain = rough_world.config.terrain
    p = terrain.period_m
    limit = terrain.half_width_m - p
    rng = np.random.default_rng(1)
    for x, y in rng.uniform(-1.9 * p, 1.9 * p, size=(200, 2)):
        sx, sy = terrain.recentre_shift(x, y)
        for s, v in ((sx, x), (sy, y)):
            assert s / p == pytest.approx(round(s / p), abs=1e-12)
            assert (s != 0) == (abs(v) > limit)
            assert abs(v + s) <= limit
        assert terrain.height(x + sx, y + sy) == pytest.approx(float(terrain.height(x, y)), abs=1e-12)
        if abs(x + sx) < terrain.half_width_m - 0.05 and abs(x) < terrain.half_width_m - 0.05:
            assert ground_height(rough_world, x + sx, y + sy) == pytest.approx(ground_height(rough_world, x, y), abs=1e-3)
    assert Terrain().recentre_shift(100.0, -100.0) == (0.0, 0.0)


def test_com_xy_continuous_across_recentre():
    """Twin worlds, one of them moved by exactly one period beyond the recentring limit:
    after a tick that world has been shifted back, and its unwrapped com_xy is the other's
    plus the period (the recentre itself adds no jump), the ground under both the same.
    The robot has landed first: a first touch of the ground is decided on margins so thin
    that the twins' rounding can differ in it (0.1 mm in one tick with hemisphere hulls)."""
    config = WorldConfig(terrain=Terrain(amplitude_m=0.075), settle_s=1.0)
    morphology = load_morphology("type1")
    reference, moved = World(morphology, config), World(morphology, config)
    p = config.terrain.period_m
    x0 = float(moved.data.qpos[0])
    assert abs(x0) > 1e-4
    sign = 1.0 if x0 > 0 else -1.0
    moved.data.qpos[0] += sign * p  # now beyond half_width − period
    assert abs(moved.data.qpos[0]) > config.terrain.half_width_m - p
    before = np.array(reference.com_xy())
    reference.step()
    moved.step()
    assert moved.data.qpos[0] == pytest.approx(reference.data.qpos[0], abs=1e-6)  # shifted back
    np.testing.assert_allclose(moved.offset_xy, [sign * p, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.array(moved.com_xy()), np.array(reference.com_xy()) + [sign * p, 0.0], atol=1e-6)
    # Across the recentre the moved world's track continues smoothly.
    track = [np.array(moved.com_xy())]
    for _ in range(20):
        reference.step()
        moved.step()
        track.append(np.array(moved.com_xy()))
    steps = np.linalg.norm(np.diff(track, axis=0), axis=1)
    assert steps.max() < 0.02
    np.testing.assert_allclose(np.array(moved.com_xy()), np.array(reference.com_xy()) + [sign * p, 0.0], atol=1e-4)
    assert np.linalg.norm(np.array(reference.com_xy()) - before) < 0.2
    assert moved.warnings() == {}


def test_flat_terrain_never_recentres():
    world = World(load_morphology("type1"), WorldConfig(settle_s=0.1))
    world.data.qpos[0] += 50.0
    world.step()
    assert world.data.qpos[0] > 49.0
    np.testing.assert_array_equal(world.offset_xy, [0.0, 0.0])
    assert world.com_xy()[0] > 49.0


@pytest.mark.parametrize("radius_m", [SPHERE_RADIUS_M, 0.2])
def test_max_height_near_is_the_highest_ground_within_the_radius(radius_m):
    """The world lifts a robot so that no sphere of it starts in the ground: the height it
    uses must be the disc's highest point (to the grid's step times the steepest slope), not
    one of a few points, an average, nor a higher point outside the disc."""
    terrain = Terrain(amplitude_m=0.15)
    tolerance = terrain.steepest_slope * radius_m / 10  # the slope over one step of the 21-point grid
    radii = radius_m * np.sqrt(np.linspace(0.0, 1.0, 200))  # dense and uniform over the disc
    angles = np.linspace(0.0, 2 * math.pi, 721)
    rr, aa = np.meshgrid(radii, angles)
    for x, y in np.random.default_rng(1).uniform(-2.5, 2.5, (30, 2)):
        dense_max = float(terrain.height(x + rr * np.cos(aa), y + rr * np.sin(aa)).max())
        assert dense_max - tolerance <= terrain.max_height_near(x, y, radius_m) <= dense_max + tolerance, (x, y)


def test_robot_spawns_above_rough_ground(rough_world):
    assert rough_world.warnings() == {}
    com = rough_world.com()
    assert com[2] > float(rough_world.config.terrain.height(com[0], com[1])) + 0.05


def test_terrain_rejects_bad_values():
    for kwargs in ({"amplitude_m": -0.1}, {"periods": 3}, {"wavenumber_rad_m": 0.0}, {"samples_per_period": 4}):
        [name] = kwargs
        with pytest.raises(ValueError, match=f"{name} must"):
            Terrain(**kwargs)


def test_terrain_steeper_than_friction_holds_is_refused():
    """The surface's steepest slope is a·b; above the friction coefficient a standing module slides."""
    terrain = Terrain(amplitude_m=0.15)
    x, y = np.meshgrid(np.linspace(0, terrain.period_m, 801), np.linspace(0, terrain.period_m, 801))
    dz_dy, dz_dx = np.gradient(terrain.height(x, y), y[:, 0], x[0])
    assert np.hypot(dz_dx, dz_dy).max() == pytest.approx(terrain.steepest_slope, rel=1e-3)
    WorldConfig(terrain=Terrain(amplitude_m=0.4))
    WorldConfig(terrain=Terrain(amplitude_m=0.8), physics=PhysicsConfig(friction=2.0))
    with pytest.raises(ValueError, match=r"slopes of up to 1\.25 .* at most 0\.4 m"):
        WorldConfig(terrain=Terrain(amplitude_m=0.5))


def test_a_robot_too_large_for_the_height_field_is_refused_and_the_command_sizes_the_field_for_it():
    """A long chain on 4 periods (5 m either way) would hang off the field's edge and fall into
    empty space once its root has drifted a period from the origin."""
    from launch.cli import build_parser, config_from_args
    from world_sim.model_builder import reach_m

    chain = load_morphology("chain:20")
    reach = reach_m(chain)
    small = Terrain(amplitude_m=0.1)
    assert small.recentre_limit_m(reach) < small.period_m
    with pytest.raises(ValueError, match="a height field of 4 terrain periods is too small for chain:20, which reaches"):
        World(chain, WorldConfig(terrain=small))
    config, _ = config_from_args(build_parser().parse_args(["run", "--robot", "chain:20", "--terrain", "0.1"]))
    terrain = config.world.terrain
    assert terrain.periods == 6 and terrain.recentre_limit_m(reach) >= terrain.period_m
    # The shipped robots keep the field and the shifts they had.
    type1 = config_from_args(build_parser().parse_args(["run", "--terrain", "0.1"]))[0].world.terrain
    assert type1.periods == 4 and type1.recentre_limit_m(reach_m(load_morphology("type1"))) == small.half_width_m - small.period_m


def test_a_large_robot_is_shifted_back_before_any_part_of_it_leaves_the_field():
    terrain = Terrain(amplitude_m=0.1, periods=6)
    reach = 3.9
    limit = terrain.recentre_limit_m(reach)
    assert terrain.recentre_shift(limit - 0.01, 0.0, reach) == (0.0, 0.0)
    shift_x, _ = terrain.recentre_shift(limit + 0.01, 0.0, reach)
    assert shift_x < 0 and limit + 0.01 + shift_x + reach <= terrain.half_width_m
