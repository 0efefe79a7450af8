"""Generated morphologies: chains and legged robots of any size."""

from __future__ import annotations

import numpy as np
import pytest

from launch.cli import build_parser, config_from_args
from launch.config import WINDOWS_PER_ITERATION
from launch.inproc import run_inproc
from launch.recorder import RunRecorder
from world_sim.morphology import MorphologyError, load_morphology
from world_sim.world import World

SPECS = {"chain:2": 2, "chain:5": 5, "chain:12": 12, "legged:1": 5, "legged:2": 8, "legged:3": 11}


@pytest.mark.parametrize("spec", SPECS)
def test_generated_robots_compile_and_settle(spec):
    morphology = load_morphology(spec)
    assert len(morphology.modules) == SPECS[spec]
    world = World(morphology)
    for _ in range(100):
        world.step()
    assert world.warnings() == {} and world.is_finite()
    assert 0.05 < world.com()[2] < 0.08, "lying flat on its spheres"
    graph = morphology.neighbours()
    assert sum(len(n) for n in graph.values()) == 2 * (len(graph) - 1), "a tree"


def test_legged_1_is_type_1s_layout():
    """The same robot under other names: root, poses, every connection with its rotation, and
    where each sphere ends up."""
    from world_sim.model_builder import place_bodies, sphere_centres

    type1_name = {"s0": "spine", "leg0a": "hind", "leg0b": "right", "leg1a": "front", "leg1b": "left"}

    def layout(morphology, rename):
        connections = sorted(((rename(c.first[0]), c.first[1]), (rename(c.second[0]), c.second[1]), c.rotation)
                             for c in morphology.connections)
        spheres = {(rename(m), half): centre.round(9).tolist()
                   for (m, half), centre in sphere_centres(place_bodies(morphology)).items()}
        return rename(morphology.root), {rename(m.id): m.pose for m in morphology.modules}, connections, spheres

    assert layout(load_morphology("legged:1"), type1_name.__getitem__) == layout(load_morphology("type1"), str)


def test_a_chain_is_a_line_of_neighbours():
    graph = load_morphology("chain:4").neighbours()
    assert graph == {"m0": ["m1"], "m1": ["m0", "m2"], "m2": ["m1", "m3"], "m3": ["m2"]}


@pytest.mark.parametrize("spec, problem", [
    ("chain:0", "N must be >= 1"),
    ("chain:-1", "a generated robot is chain:N or legged:S with whole numbers N, S >= 1"),
    ("legged:two", "a generated robot is chain:N or legged:S"),
    ("chain:\u0663", "a generated robot is chain:N or legged:S"),  # an Arabic-Indic 3: it ran as chain:3
    ("chain:05", "a generated robot is chain:N or legged:S"),  # it ran as chain:5, recorded as chain:05
    ("chain:65", "at most 64 modules, this would have 65"),
    ("snake:3", "no such morphology file (shipped: type1, type2, type2star; generated: chain:N, legged:S)"),
])
def test_bad_generator_specs_are_named(spec, problem):
    with pytest.raises(MorphologyError) as caught:
        load_morphology(spec)
    assert str(caught.value).startswith(f"{spec}: ") and problem in str(caught.value)


def test_a_chain_lies_flat_in_a_staircase():
    from world_sim.model_builder import place_bodies, sphere_centres

    centres = np.array(list(sphere_centres(place_bodies(load_morphology("chain:6"))).values()))
    assert np.ptp(centres[:, 2]) < 1e-9, "every sphere on the ground"
    assert np.ptp(centres[:, 0]) > 0.3 and np.ptp(centres[:, 1]) > 0.3, "not a straight line (it would roll)"


def rewards_of_run(spec: str, learner: str, duration_s: int, out_dir) -> np.ndarray:
    """Rewards (m/s) of a run of ``spec`` with the command's default settings."""
    args = build_parser().parse_args(["run", "--robot", spec, "--duration", str(duration_s), "--seed", "1",
                                      "--learner", learner])
    config, _ = config_from_args(args)
    recorder = RunRecorder(out_dir, config.to_dict(), WINDOWS_PER_ITERATION, config.reward.measured_s)
    run_inproc(config, load_morphology(spec), recorder)
    recorder.close()
    return np.array(recorder.rewards)


@pytest.mark.slow
# legged:1 is Type 1 (test_legged_1_is_type_1s_layout), whose learning test_published_results checks
@pytest.mark.parametrize("spec", ["chain:2", "chain:5", "legged:2"])
def test_generated_robots_learn_with_the_default_settings(spec, tmp_path):
    """Over its last 50 s of 200 s of SPSA the robot walks faster than its initial gait
    (θ = 0.5) kept frozen, measured over the last 50 s of 80 s, where it is steady (its means
    over 30–80 s and 80–130 s differ by 2 % at most). (At seed 1 the learned gaits are about
    2.0, 1.5 and 4.7 times as fast; 3.1, 2.2 and 6.7 times after 400 s.)"""
    learned = rewards_of_run(spec, "spsa", 200, tmp_path / "spsa")
    initial = rewards_of_run(spec, "frozen", 80, tmp_path / "frozen")
    last_50_s = len(learned) // 4
    assert len(initial) > last_50_s
    assert learned[-last_50_s:].mean() > initial[-last_50_s:].mean()
