"""The simulation options reach the physics of the compiled model."""

import mujoco

from launch.cli import build_parser, config_from_args
from world_sim.model_builder import PhysicsConfig
from world_sim.world import World


def velocity_gains(args: list[str]) -> set[float]:
    config, morphology = config_from_args(build_parser().parse_args(["run", *args]))
    model = World(morphology, config.world).model
    velocity = [i for i in range(model.nu) if model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE]
    assert len(velocity) == model.nu == 15
    return {float(model.actuator_gainprm[i][0]) for i in velocity} | {config.world.physics.velocity_gain_nm_s}


def test_the_servo_velocity_gain_reaches_every_actuator():
    assert velocity_gains([]) == {PhysicsConfig.velocity_gain_nm_s}
    assert velocity_gains(["--servo-velocity-gain", "100"]) == {100.0}
