"""The simulation options reach the physics of the compiled model."""

import mujoco
import numpy as np
import pytest

from launch.cli import build_parser, config_from_args
from world_sim.model_builder import PhysicsConfig, joint_name
from world_sim.module_geometry import JOINTS
from world_sim.world import World


def world_from_cli(args: list[str]) -> World:
    config, morphology = config_from_args(build_parser().parse_args(["run", *args]))
    return World(morphology, config.world)


def velocity_gains(args: list[str]) -> set[float]:
    world = world_from_cli(args)
    model = world.model
    velocity = [i for i in range(model.nu) if model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE]
    assert len(velocity) == model.nu == 15
    return {float(model.actuator_gainprm[i][0]) for i in velocity} | {world.config.physics.velocity_gain_nm_s}


def test_the_servo_velocity_gain_reaches_every_actuator():
    assert velocity_gains([]) == {PhysicsConfig.velocity_gain_nm_s}
    assert velocity_gains(["--servo-velocity-gain", "100"]) == {100.0}


def commanded_speeds(gain_args: list[str], error_rad: float) -> np.ndarray:
    """The servos' speed commands (rad/s) after one physics step in which every set-point of
    module `front` leads its joint angle by error_rad."""
    world = world_from_cli(["--control-period", "0.002", "--physics-step", "0.002", *gain_args])
    world.set_targets("front", world.joint_angles("front") + error_rad)
    world.step()
    servos = [mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_ACTUATOR, joint_name("front", j)) for j in JOINTS]
    return world.data.ctrl[servos]


def test_the_servo_position_gain_sets_the_commanded_speed_per_radian_of_error():
    np.testing.assert_allclose(commanded_speeds([], 0.01), PhysicsConfig.position_gain_1_s * 0.01, rtol=1e-9)
    np.testing.assert_allclose(commanded_speeds(["--servo-position-gain", "7"], 0.01), 0.07, rtol=1e-9)
    np.testing.assert_allclose(commanded_speeds(["--servo-position-gain", "7"], 1.0), PhysicsConfig.max_speed_rad_s)


def test_the_physics_option_sets_any_other_physical_constant():
    default = world_from_cli([]).model
    world = world_from_cli(["--physics", "restitution=0.2", "--physics", "contact_dampratio=0.3",
                            "--physics", "armature_kg_m2=0.05", "--physics", "module_mass_kg=1.5",
                            "--physics", "torque_limit_nm=3"])
    model = world.model
    assert world.config.physics.restitution == 0.2  # read by each physics step's bounce
    robot_geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] != 0]
    np.testing.assert_array_equal(model.geom_solref[robot_geoms, 1], 0.3)
    np.testing.assert_array_equal(default.geom_solref[robot_geoms, 1], PhysicsConfig.contact_dampratio)
    servo_dofs = model.jnt_dofadr[model.actuator_trnid[:, 0]]
    np.testing.assert_array_equal(model.dof_armature[servo_dofs], 0.05)
    np.testing.assert_array_equal(model.actuator_forcerange, [[-3.0, 3.0]] * model.nu)
    assert model.body_mass.sum() == pytest.approx(5 * 1.5)
    assert default.body_mass.sum() == pytest.approx(5 * PhysicsConfig.module_mass_kg)
