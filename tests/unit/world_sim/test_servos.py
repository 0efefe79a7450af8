"""Servo limits (paper §4: 5 N·m, 2.62 rad/s) and locked (failed) modules."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from world_sim.morphology import load_morphology
from world_sim.model_builder import PhysicsConfig
from world_sim.world import LOCK_CAPTURE_RAD, World, WorldConfig

MAX_SPEED = 2.62


def swing(world: World, modules, t: float, amplitude_rad: float = 1.3) -> None:
    """Set-points for ``modules`` at time t (s): a sine of amplitude_rad (fast and large by
    default) at 0.8 Hz, each module and joint shifted in phase by its index."""
    for i, module in enumerate(modules):
        world.set_targets(module, [amplitude_rad * math.sin(2 * math.pi * 0.8 * t + i + j) for j in range(3)])


@pytest.fixture(scope="module")
def type1():
    return load_morphology("type1")


@pytest.mark.parametrize("module, target", [("front", 1.5), ("front", -1.5), ("left", 1.5)])
def test_servo_never_exceeds_max_speed(type1, module, target):
    world = World(type1)
    world.set_targets(module, [target] * 3)
    speeds = []
    for _ in range(100):  # 2 s
        world.step()
        speeds.append(np.abs(world.joint_speeds(module)))
    speeds = np.array(speeds)
    # The step was actually followed (the servo moved at about its top speed).
    np.testing.assert_allclose(world.joint_angles(module), [target] * 3, atol=0.05)
    assert speeds.max() > 0.9 * MAX_SPEED
    peak = float(speeds.max())
    assert peak <= MAX_SPEED * (1 + 1e-9), f"max joint speed {peak:.4f} rad/s on {module} (limit {MAX_SPEED})"


def test_no_joint_exceeds_max_speed_while_every_joint_swings(type1):
    """Braking some joints changes the speeds of the others: none may end a tick over the limit."""
    world = World(type1)
    peak = 0.0
    for k in range(250):  # 5 s of fast, large swings on all 15 joints
        t = k * world.config.control_period_s
        swing(world, world.module_ids, t)
        world.step()
        peak = max(peak, max(float(np.abs(world.joint_speeds(m)).max()) for m in world.module_ids))
    assert world.brake_counts[2] > 0, "the scenario never braked several joints at once"
    assert peak <= MAX_SPEED * (1 + 1e-9), f"a joint reached {peak:.4f} rad/s (limit {MAX_SPEED})"
    assert world.warnings() == {}


def test_servo_step_reaches_target_at_max_speed_not_faster(type1):
    """A 1.5 rad step takes at least 1.5 / 2.62 s to complete."""
    world = World(type1)
    world.set_targets("front", [1.5, 1.5, 1.5])
    ticks = 0
    while np.abs(world.joint_angles("front")).min() < 1.5 * 0.95 and ticks < 200:
        world.step()
        ticks += 1
    assert ticks * world.config.control_period_s >= 0.95 * 1.5 / MAX_SPEED
    assert ticks < 200


def test_locked_module_is_driven_to_its_lock_by_its_servos_and_holds_there_under_load(type1):
    world = World(type1)
    world.set_targets("front", [0.6, -0.6, 0.6])
    for _ in range(50):
        world.step()
    assert np.abs(world.joint_angles("front")).min() > 0.5
    world.lock_module("front")  # back to its initial angles, 0
    front = world._slot["front"]
    angles, driven = [], []
    for k in range(300):  # 6 s of a vigorous gait on the other four modules
        t = k * world.config.control_period_s
        swing(world, ("spine", "hind", "left", "right"), t)
        swing(world, ("front",), t)  # ignored
        world.step()
        angles.append(world.joint_angles("front"))
        driven.append(world.locking[front].copy())
        # Until a joint is held, only its servo moves it: no constraint, which no torque limit binds.
        assert not world.data.eq_active[world._lock_eq[front]][world.locking[front]].any()
    angles, driven = np.array(angles), np.array(driven)
    # 0.6 rad at no more than the servo speed take ≥ 0.23 s (12 ticks).
    assert np.abs(angles[5]).max() > 0.2 and driven[5].all()
    held_from = int(np.flatnonzero(~driven.any(axis=1))[0])
    assert held_from < 50, "every joint settled and was locked within a second"
    held = angles[held_from:]
    assert np.abs(held[0]).max() <= LOCK_CAPTURE_RAD
    # The lock is an equality constraint with a 4 ms time constant (two physics steps): the
    # swinging robot's impacts push it by up to about 0.01 rad for a moment; on average it
    # holds ten times closer.
    moved = np.abs(held - held[0])
    assert moved.max() < 0.02, f"locked joints moved by {moved.max():.4f} rad"
    assert moved.mean() < 0.002, f"locked joints moved by {moved.mean():.4f} rad on average"
    # The rest of the robot did move (the lock was under load).
    assert np.abs(world.joint_angles("spine")).max() > 0.3
    assert world.warnings() == {}


def test_lock_at_given_angles_and_unlock(type1):
    world = World(type1)
    world.lock_module("hind", [0.3, -0.2, 0.1])
    for _ in range(50):
        world.step()
    assert world.locked[world._slot["hind"]].all()
    np.testing.assert_allclose(world.joint_angles("hind"), [0.3, -0.2, 0.1], atol=LOCK_CAPTURE_RAD)
    world.unlock_module("hind")
    world.set_targets("hind", [-0.5, -0.5, -0.5])
    for _ in range(50):
        world.step()
    np.testing.assert_allclose(world.joint_angles("hind"), [-0.5, -0.5, -0.5], atol=0.05)


@pytest.mark.parametrize("torque_at_max_speed", [None, 2.5, 0.0])
def test_the_driving_torque_falls_with_the_speed_down_to_its_value_at_max_speed(type1, torque_at_max_speed):
    """With one physics step per tick, each servo's torque in its joint's direction of turning
    stays within the line from 5 N·m at rest to torque_at_max_speed at 2.62 rad/s, evaluated at
    the speed the step started with; braking torque stays up to the full 5 N·m."""
    physics = PhysicsConfig(velocity_gain_nm_s=100.0, torque_at_max_speed_nm=torque_at_max_speed)
    world = World(type1, WorldConfig(control_period_s=physics.timestep_s, physics=physics))
    limit, at_max_speed = physics.torque_limit_nm, physics.drive_torque_at_max_speed_nm
    servos, dofs = world._actuator, world._dadr
    driving_peak, braking_peak, fast = 0.0, 0.0, 0.0
    for k in range(1000):  # 2 s of fast, large swings on all 15 joints
        t = k * physics.timestep_s
        swing(world, world.module_ids, t)
        speed = world.data.qvel[dofs].copy()
        world.step()
        torque = world.data.actuator_force[servos]
        drive = np.maximum(0.0, limit - (limit - at_max_speed) * np.abs(speed) / MAX_SPEED)
        driving = torque * np.sign(speed) > 0
        assert np.all(np.abs(torque[driving]) <= drive[driving] + 1e-9)
        assert np.all(np.abs(torque) <= limit + 1e-9)
        fast = max(fast, float(np.abs(speed[driving]).max(initial=0.0)))
        driving_peak = max(driving_peak, float((np.abs(torque[driving]) / np.maximum(drive[driving], 1e-9)).max(initial=0)))
        braking_peak = max(braking_peak, float(np.abs(torque[~driving]).max(initial=0.0)))
    assert fast > 0.5 * MAX_SPEED, "no joint drove at speed"
    assert driving_peak > 0.999, "the limit never bound"
    assert braking_peak > 0.999 * limit, "no servo braked with its full torque"


def test_the_torque_at_max_speed_cannot_exceed_the_torque_limit():
    with pytest.raises(ValueError, match="torque_at_max_speed_nm must be in"):
        PhysicsConfig(torque_limit_nm=3.0, torque_at_max_speed_nm=4.0)
    assert PhysicsConfig(torque_limit_nm=3.0).drive_torque_at_max_speed_nm == 3.0


SERVOS = {"compliant servo": 2.0, "stiff servo": 100.0}
"""Velocity-loop gains (N·m per rad/s) that the limiter tests run with."""


@pytest.mark.parametrize("velocity_gain", SERVOS.values(), ids=SERVOS.keys())
def test_no_joint_turns_further_in_one_physics_step_than_max_speed_allows(type1, velocity_gain):
    """Braked joints also move no further than their braked speed: the step's positions are
    integrated again from the braked velocities. Integrated with the unbraked ones, they had turned
    at up to 4.7 rad/s with the compliant servo and 9.5 rad/s with the stiff one."""
    physics = PhysicsConfig(velocity_gain_nm_s=velocity_gain)
    world = World(type1, WorldConfig(control_period_s=physics.timestep_s, physics=physics))
    largest_turn = 0.0
    for k in range(1000):  # 2 s of fast, large swings on all 15 joints
        swing(world, world.module_ids, k * physics.timestep_s)
        before = world.data.qpos[world._qadr].copy()
        world.step()
        largest_turn = max(largest_turn, float(np.abs(world.data.qpos[world._qadr] - before).max()))
    assert world.brake_counts[1:].sum() > 100, "the limiter hardly braked"
    assert largest_turn <= MAX_SPEED * physics.timestep_s * (1 + 1e-9), (
        f"a joint turned {largest_turn / physics.timestep_s:.3f} rad/s in one step (limit {MAX_SPEED})")


def momentum(world: World) -> tuple[float, float]:
    """Magnitudes of the robot's linear momentum (kg·m/s) and of its angular momentum about its
    centre of mass (N·m·s), from a copy of its state."""
    data = mujoco.MjData(world.model)
    data.qpos[:], data.qvel[:] = world.data.qpos, world.data.qvel
    mujoco.mj_forward(world.model, data)
    mujoco.mj_subtreeVel(world.model, data)
    root = world.model.body_rootid[world._root_body]
    linear = data.subtree_linvel[root] * world.model.body_subtreemass[root]
    return float(np.linalg.norm(linear)), float(np.linalg.norm(data.subtree_angmom[root]))


@pytest.mark.parametrize("velocity_gain", SERVOS.values(), ids=SERVOS.keys())
def test_a_robot_in_the_air_keeps_its_momentum_while_the_limiter_brakes(type1, velocity_gain):
    """Servo torques and braking impulses are internal: a robot at rest in the air, with no
    gravity, swinging every joint as fast as it can, has almost no momentum 3 s later (0.004
    kg·m/s and 0.0002 N·m·s with the stiff servo: the integrator's error). Integrating the
    positions with the unbraked speeds had given it 0.44 and 0.23, and the compliant one's
    robot 0.016 and 0.007."""
    world = World(type1, WorldConfig(physics=PhysicsConfig(velocity_gain_nm_s=velocity_gain)))
    world.model.opt.gravity[:] = 0.0
    world.data.qpos[2] += 5.0
    world.data.qvel[:] = 0.0
    for tick in range(150):
        for i, module in enumerate(world.module_ids):
            world.set_targets(module, [1.2 * math.sin(0.4 * tick + 3 * i + j) for j in range(3)])
        world.step()
    assert world.brake_counts[2] > 500 and world.data.ncon == 0
    linear, angular = momentum(world)
    assert linear < 0.01 and angular < 0.002, f"momentum {linear:.4f} kg·m/s, {angular:.4f} N·m·s"


def chatter_share(velocity_gain: float) -> float:
    """Share of joint-steps, over 6 s of Type 1 tracking a 0.5 rad sine on every joint with one
    physics step per tick, at which a joint's speed changed by more than 1 rad/s and then by
    more than 1 rad/s back: a velocity loop oscillating at the step rate."""
    physics = PhysicsConfig(velocity_gain_nm_s=velocity_gain)
    world = World(load_morphology("type1"), WorldConfig(control_period_s=physics.timestep_s, physics=physics))
    speeds = []
    for k in range(3000):
        swing(world, world.module_ids, k * physics.timestep_s, amplitude_rad=0.5)
        world.step()
        speeds.append(world.data.qvel[world._dadr].copy())
    change = np.diff(np.array(speeds), axis=0)
    reversals = (change[1:] * change[:-1] < 0) & (np.abs(change[1:]) > 1.0) & (np.abs(change[:-1]) > 1.0)
    return float(reversals.mean())


def test_the_default_servo_does_not_chatter():
    """A velocity loop far stiffer than the light joints' inertia over one physics step
    (about 1 N·m·s/rad at 2 ms) turns its clamped torque into a ±5 N·m bang-bang at the step
    rate; the default gain must stay clear of it (0 reversals; 0.1 % at 4 N·m per rad/s)."""
    assert chatter_share(PhysicsConfig().velocity_gain_nm_s) == 0.0


def test_a_stiff_velocity_loop_chatters():
    """Guard for the test above: its measure sees the chatter of a 100 N·m per rad/s loop (45 %
    of joint-steps), which drove joints back and forth at ±2.3 rad/s while holding a set-point."""
    assert chatter_share(100.0) > 0.2
