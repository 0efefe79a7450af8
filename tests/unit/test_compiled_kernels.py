"""The Numba-compiled loops give the bits of their Python source run on Python floats.

The same scenario runs twice: here, compiled, and in a subprocess with NUMBA_DISABLE_JIT=1,
where the kernels run as the plain Python they are written in. Fast-math, a fused
multiply-add or a reordered sum in the compiled code would show up as differing bits.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np

THIS_FILE = os.path.abspath(__file__)


def oscillator_bits() -> list[str]:
    """Final oscillator states of modules with random parameters, phases and neighbours."""
    from module_agent.cpg import CpgConfig, ModuleCpg, unscale

    rng = np.random.default_rng(7)
    bits = []
    for case in range(30):
        theta = rng.random(9)
        if case % 5 == 0:
            theta[0] = 0.0  # amplitude 0: the 1/r guard
        cpg = ModuleCpg(CpgConfig(substeps=1 + case % 2), unscale(theta), initial_phase_rad=rng.uniform(-3, 3))
        neighbours = [tuple(rng.normal(size=2)) for _ in range(case % 4)]
        for _ in range(100):
            cpg.step(0.02, neighbours)
        bits += [v.hex() for v in cpg.x + cpg.y]
    return bits


def run_world_scenario():
    """Type 1 after large, fast set-point swings (the speed limiter brakes one and several
    joints at once) with one module locked half-way."""
    from world_sim.morphology import load_morphology
    from world_sim.world import World

    world = World(load_morphology("type1"))
    for tick in range(150):
        if tick == 75:
            world.lock_module("left")
        for i, module_id in enumerate(world.module_ids):
            world.set_targets(module_id, [1.2 * math.sin(0.4 * tick + 3 * i + j) for j in range(3)])
        world.step()
    return world


def world_bits() -> list[str]:
    """The scenario's final joint state."""
    world = run_world_scenario()
    return [float(v).hex() for v in np.concatenate([world.data.qpos, world.data.qvel])]


def scenario() -> dict:
    return {"oscillators": oscillator_bits(), "world": world_bits()}


def test_compiled_kernels_compute_the_bits_of_their_python_source():
    assert os.environ.get("NUMBA_DISABLE_JIT", "0") == "0", "with Numba off here too, both sides would be Python"
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    code = f"import json, runpy; print(json.dumps(runpy.run_path({THIS_FILE!r})['scenario']()))"
    interpreted = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert interpreted.returncode == 0, interpreted.stderr
    compiled = scenario()
    assert json.loads(interpreted.stdout) == compiled


def test_the_world_scenario_goes_through_every_branch_of_the_limiter():
    """Guard for the test above: its world scenario brakes no, one and several joints, grows the
    set of braked joints within a step, and has joints leave it."""
    world = run_world_scenario()
    no_brake, one_joint, several_joints = world.brake_counts
    assert no_brake > 0 and one_joint > 0 and several_joints > 0
    grown, left = world.braked_set_changes
    assert grown > 0 and left > 0
