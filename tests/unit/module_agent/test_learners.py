"""Learners over the nine scaled parameters: SPSA (eqs. 4-6), random search, frozen."""

from __future__ import annotations

import logging
import importlib.metadata
from importlib.metadata import EntryPoint

import numpy as np
import pytest

from module_agent import learners
from module_agent.cpg import N_PARAMS
from module_agent.learners import (
    LEARNERS,
    FrozenLearner,
    Learner,
    RandomSearchLearner,
    SpsaConfig,
    SpsaLearner,
    freeze,
    make_learner,
    restore_learner,
)

MID = np.full(N_PARAMS, 0.5)


def objective(theta, target):
    return 1.0 - float(np.sum((np.asarray(theta) - target) ** 2))


def run_spsa(learner: SpsaLearner, target, iterations: int, noise: float, noise_seed: int = 99):
    """Drive a learner on the noisy concave objective; return the estimates after every
    iteration (starting with the initial one), the window kinds and the window params."""
    noise_rng = np.random.default_rng(noise_seed)
    thetas, kinds, windows = [learner.theta.copy()], [], []
    for _ in range(2 * iterations):
        params, kind = learner.window_params()
        kinds.append(kind)
        windows.append(params)
        learner.observe(objective(params, target) + noise * noise_rng.standard_normal())
        if kind == "minus":
            thetas.append(learner.theta.copy())
    return np.array(thetas), kinds, np.array(windows)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_spsa_climbs_noisy_concave_function(seed):
    target = np.random.default_rng(seed + 50).uniform(0.1, 0.9, N_PARAMS)
    config = SpsaConfig(gain_a=0.05, perturbation_c=0.05, max_step=0.05)
    learner = SpsaLearner(MID, np.random.default_rng(seed), config)
    thetas, _, _ = run_spsa(learner, target, iterations=300, noise=0.005)
    start_error = np.abs(MID - target).max()
    final = thetas[-20:].mean(axis=0)
    assert np.abs(final - target).max() < 0.05, (final, target)
    assert np.abs(final - target).max() < 0.5 * start_error
    assert objective(final, target) > objective(MID, target)


@pytest.mark.parametrize(
    "target",
    [
        np.array([0.0, 1.0, 0.0, 1.0, 0.3, 0.7, 0.0, 1.0, 0.5]),  # several optima on the boundary
        np.array([-0.5, 1.5, 0.2, 0.8, -1.0, 2.0, 0.5, 0.5, 1.2]),  # optimum outside [0, 1]
    ],
)
def test_spsa_steps_bounded_and_stays_in_unit_box(target):
    config = SpsaConfig()  # paper's c = 0.025, ε = 0.05
    learner = SpsaLearner(MID, np.random.default_rng(3), config)
    thetas, kinds, windows = run_spsa(learner, target, iterations=200, noise=0.01)
    steps = np.abs(np.diff(thetas, axis=0))
    assert steps.max() <= config.max_step + 1e-12
    assert steps.max() > 0.9 * config.max_step  # the clip is actually exercised
    assert thetas.min() >= 0.0 and thetas.max() <= 1.0
    assert windows.min() >= 0.0 and windows.max() <= 1.0
    # θ is pushed onto the boundary (and clipped there) where the optimum is at or beyond it.
    on_low, on_high = target <= 0.0, target >= 1.0
    assert np.all((thetas[:, on_low] == 0.0).any(axis=0))
    assert np.all((thetas[:, on_high] == 1.0).any(axis=0))
    assert np.all(thetas[-20:, on_low].mean(axis=0) < 0.1)
    assert np.all(thetas[-20:, on_high].mean(axis=0) > 0.8)
    assert kinds == ["plus", "minus"] * 200


def test_spsa_window_params_are_theta_plus_and_minus_c_delta():
    config = SpsaConfig(gain_a=0.15, perturbation_c=0.05)
    learner = SpsaLearner(np.linspace(0.2, 0.8, N_PARAMS), np.random.default_rng(7), config)
    theta, delta = learner.theta.copy(), learner.delta.copy()
    assert set(np.unique(delta)) <= {-1.0, 1.0}
    plus, kind_plus = learner.window_params()
    learner.observe(0.3)
    minus, kind_minus = learner.window_params()
    assert (kind_plus, kind_minus) == ("plus", "minus")
    np.testing.assert_allclose(plus, theta + 0.05 * delta, atol=1e-15)
    np.testing.assert_allclose(minus, theta - 0.05 * delta, atol=1e-15)
    np.testing.assert_array_equal(learner.theta, theta)  # no update halfway through
    learner.observe(0.1)
    # Δθ = a (y+ − y−) / (2c) / Δ, clipped to ε: here 0.15 · 0.2 / 0.1 = 0.3 → ε.
    np.testing.assert_allclose(learner.theta, theta + 0.05 * delta, atol=1e-12)
    assert learner.iteration == 1


def test_spsa_small_gradient_step_is_not_clipped():
    config = SpsaConfig(gain_a=0.15, perturbation_c=0.025, max_step=0.05)
    learner = SpsaLearner(MID, np.random.default_rng(8), config)
    theta, delta = learner.theta.copy(), learner.delta.copy()
    learner.observe(0.101)
    learner.observe(0.100)
    expected = 0.15 * 0.001 / 0.05 / delta  # a · ĝ, below ε
    np.testing.assert_allclose(learner.theta - theta, expected, rtol=1e-9)


def test_spsa_perturbed_params_clipped_at_boundary():
    theta = np.array([0.0, 1.0, 0.01, 0.99, 0.5, 0.0, 1.0, 0.0, 1.0])
    learner = SpsaLearner(theta, np.random.default_rng(4), SpsaConfig(perturbation_c=0.05))
    for _ in range(20):
        params, _ = learner.window_params()
        assert params.min() >= 0.0 and params.max() <= 1.0
        learner.observe(0.0)  # equal rewards: no update
    np.testing.assert_array_equal(learner.theta, theta)


def test_spsa_same_seed_same_sequence_different_seed_different_delta():
    target = np.full(N_PARAMS, 0.3)

    def sequence(seed):
        learner = SpsaLearner(MID, np.random.default_rng(seed), SpsaConfig())
        deltas = []
        for _ in range(5):
            deltas.append(learner.delta.copy())
            learner.observe(objective(learner.window_params()[0], target))
            learner.observe(objective(learner.window_params()[0], target))
        return np.array(deltas), learner.theta.copy()

    deltas_a, theta_a = sequence(11)
    deltas_b, theta_b = sequence(11)
    deltas_c, theta_c = sequence(12)
    np.testing.assert_array_equal(deltas_a, deltas_b)
    np.testing.assert_array_equal(theta_a, theta_b)
    assert not np.array_equal(deltas_a, deltas_c)
    assert not np.array_equal(theta_a, theta_c)
    # Δ is redrawn every iteration.
    assert len({tuple(d) for d in deltas_a}) > 1


def test_spsa_config_defaults_are_the_documented_gains():
    """Table 1b's c = 0.025 (Type 1's) and ε = 5 % of the range, and a = 0.03 per (m/s): the
    paper's a = 0.00015 names no unit, and 0.03 is this project's measured choice (README,
    "Reading the paper as a specification"; docs/tuning.md)."""
    assert SpsaConfig() == SpsaConfig(gain_a=0.03, perturbation_c=0.025, max_step=0.05)


def test_spsa_config_rejects_bad_values():
    for kwargs in ({"gain_a": 0.0}, {"perturbation_c": -0.1}, {"max_step": 0.0}, {"perturbation_c": 0.5}):
        [name] = kwargs
        with pytest.raises(ValueError, match=f"^{name} must"):
            SpsaConfig(**kwargs)


def test_learner_rejects_theta_outside_unit_box_or_wrong_shape():
    with pytest.raises(ValueError, match=r"theta must lie in \[0, 1\]"):
        SpsaLearner(np.full(N_PARAMS, 1.2), np.random.default_rng(0), SpsaConfig())
    with pytest.raises(ValueError, match=r"theta must have shape \(9,\)"):
        RandomSearchLearner(np.full(N_PARAMS - 1, 0.5), np.random.default_rng(0))


def test_random_search_best_so_far_and_fresh_windows():
    learner = RandomSearchLearner(MID, np.random.default_rng(5))
    np.testing.assert_array_equal(learner.theta, MID)
    target = np.full(N_PARAMS, 0.8)
    best_reward, best_theta, previous = -np.inf, None, None
    rewards = []
    for _ in range(60):
        params, kind = learner.window_params()
        assert kind == "random"
        assert params.shape == (N_PARAMS,)
        assert params.min() >= 0.0 and params.max() <= 1.0
        if previous is not None:
            assert not np.allclose(params, previous)
        previous = params.copy()
        reward = objective(params, target)
        rewards.append(reward)
        learner.observe(reward)
        if reward > best_reward:
            best_reward, best_theta = reward, params.copy()
        np.testing.assert_array_equal(learner.theta, best_theta)
        assert learner.best_reward == best_reward
    assert learner.iteration == 60
    # The estimate did change several times (the best-so-far track is not trivial).
    assert sum(r == max(rewards[: i + 1]) for i, r in enumerate(rewards)) >= 3


def test_random_search_keeps_the_first_theta_of_a_tied_best_reward():
    """The estimate is the best θ seen *so far*: a later window that only equals the best
    reward (a robot that does not move scores 0.0 again and again) must not replace it."""
    learner = RandomSearchLearner(MID, np.random.default_rng(7))
    first, _ = learner.window_params()
    learner.observe(0.2)
    tied, _ = learner.window_params()
    learner.observe(0.2)
    assert not np.array_equal(first, tied)
    np.testing.assert_array_equal(learner.theta, first)
    assert learner.best_reward == 0.2


def aligned_window(learner: SpsaLearner, window: int, reward: float | None) -> str:
    """Run one robot window as a controller does; reward None: it never arrived."""
    learner.align(window)
    _, kind = learner.window_params()
    if reward is not None:
        learner.observe(reward)
    return kind


def test_in_a_robot_spsa_pairs_are_the_even_and_odd_windows_whatever_rewards_are_missing():
    learner = SpsaLearner(MID, np.random.default_rng(2), SpsaConfig())
    kinds = [aligned_window(learner, 0, 0.3), aligned_window(learner, 1, None),  # the minus reward is lost
             aligned_window(learner, 2, None), aligned_window(learner, 3, 0.1)]  # and then the plus one
    assert kinds == ["plus", "minus", "plus", "minus"]
    np.testing.assert_array_equal(learner.theta, MID)  # neither pair is learnt from
    assert learner.iteration == 0 and learner.reward_plus is None
    kinds = [aligned_window(learner, 4, 0.3), aligned_window(learner, 5, 0.1)]
    assert kinds == ["plus", "minus"] and learner.iteration == 1
    assert not np.array_equal(learner.theta, MID)


def test_in_a_robot_spsa_never_pairs_windows_of_two_iterations_after_missing_a_window():
    """A module that ran windows 0 and 1, then missed window 2 and came back for window 3 from
    its first tick, must not pair window 0's plus reward with window 3's minus one."""
    learner = SpsaLearner(MID, np.random.default_rng(2), SpsaConfig())
    aligned_window(learner, 0, 0.3)
    aligned_window(learner, 1, None)  # its reward is not learnt from: the module missed what followed
    aligned_window(learner, 3, 0.1)
    np.testing.assert_array_equal(learner.theta, MID)
    assert learner.iteration == 0


def test_aligned_spsa_with_every_reward_computes_what_it_computes_on_its_own():
    on_its_own, aligned = (SpsaLearner(MID, np.random.default_rng(4), SpsaConfig()) for _ in range(2))
    for window in range(40):
        reward = 0.01 * (window % 7)
        on_its_own.window_params()
        on_its_own.observe(reward)
        aligned_window(aligned, window, reward)
    np.testing.assert_array_equal(on_its_own.theta, aligned.theta)
    assert on_its_own.iteration == aligned.iteration == 20


def test_a_restored_spsa_learner_keeps_the_kind_of_its_coming_window():
    learner = SpsaLearner(MID, np.random.default_rng(5), SpsaConfig())
    aligned_window(learner, 0, None)
    learner.align(1)  # a minus window whose plus reward never came
    restored = restore_learner(learner.state(), SpsaConfig())
    restored.observe(0.2)
    assert restored.iteration == 0 and restored.window_params()[1] == "plus"


def test_a_random_search_resumed_during_a_window_keeps_that_windows_theta():
    learner = RandomSearchLearner(MID, np.random.default_rng(8))
    learner.observe(0.1)
    running, _ = learner.window_params()
    restored = restore_learner(learner.state(), SpsaConfig())  # a checkpoint at the window's start
    for resumed in (learner, restored):
        resumed.observe(0.9)
    np.testing.assert_array_equal(restored.theta, running)
    np.testing.assert_array_equal(restored.theta, learner.theta)


def test_random_search_estimate_not_aliased_to_returned_params():
    learner = RandomSearchLearner(MID, np.random.default_rng(6))
    params, _ = learner.window_params()
    learner.observe(1.0)
    params[:] = -1.0
    assert learner.theta.min() >= 0.0


def test_freeze_keeps_theta_and_runs_it_unchanged():
    learner = SpsaLearner(MID, np.random.default_rng(9), SpsaConfig())
    target = np.full(N_PARAMS, 0.2)
    for _ in range(6):
        learner.observe(objective(learner.window_params()[0], target))
    learner.observe(objective(learner.window_params()[0], target))  # a pending "plus" window
    theta = learner.theta.copy()
    assert not np.array_equal(theta, MID)
    frozen = freeze(learner)
    assert isinstance(frozen, FrozenLearner)
    assert frozen.iteration == learner.iteration
    for reward in (0.0, 5.0, -3.0, 100.0):
        params, kind = frozen.window_params()
        assert kind == "frozen"
        np.testing.assert_array_equal(params, theta)
        frozen.observe(reward)
        np.testing.assert_array_equal(frozen.theta, theta)
    # What it returns is a copy: mutating it does not change the learner.
    params[:] = 0.0
    np.testing.assert_array_equal(frozen.window_params()[0], theta)


def test_make_learner():
    rng = np.random.default_rng(0)
    config = SpsaConfig(perturbation_c=0.05)
    spsa = make_learner("spsa", rng, config)
    assert isinstance(spsa, SpsaLearner) and spsa.config is config
    np.testing.assert_array_equal(spsa.theta, MID)
    assert isinstance(make_learner("random", rng, config), RandomSearchLearner)
    frozen = make_learner("frozen", rng, config, theta=np.full(N_PARAMS, 0.25))
    assert isinstance(frozen, FrozenLearner)
    np.testing.assert_array_equal(frozen.window_params()[0], np.full(N_PARAMS, 0.25))
    with pytest.raises(ValueError):
        make_learner("adam", rng, config)


class HillClimber(Learner):
    """A learner of the kind a user adds: a "base" window at θ, then a "trial" window at θ
    plus Gaussian noise, kept if it scored better."""

    name = "hill"

    def __init__(self, theta, rng):
        super().__init__(theta, rng)
        self.kind, self.base_reward, self.trial = "base", None, self.theta.copy()

    def window_params(self):
        if self.kind == "trial":
            self.trial = np.clip(self.theta + self.rng.normal(0.0, 0.05, N_PARAMS), 0.0, 1.0)
            return self.trial.copy(), "trial"
        return self.theta.copy(), "base"

    def observe(self, reward_m_s):
        if self.kind == "base":
            self.kind, self.base_reward = "trial", reward_m_s
            return
        if reward_m_s > self.base_reward:
            self.theta = self.trial.copy()
        self.kind = "base"
        self.iteration += 1

    def state(self):
        return {**super().state(), "kind": self.kind, "base_reward": self.base_reward, "trial": self.trial.tolist()}

    def load_state(self, state):
        super().load_state(state)
        self.kind, self.base_reward, self.trial = state["kind"], state["base_reward"], np.array(state["trial"])


def test_a_learner_added_to_learners_is_built_and_resumed_by_name(monkeypatch):
    monkeypatch.setitem(LEARNERS, "hill", lambda theta, rng, _spsa: HillClimber(theta, rng))
    target = np.full(N_PARAMS, 0.3)
    original = make_learner("hill", np.random.default_rng(7), SpsaConfig())
    for _ in range(5):  # stop after a base window: half an iteration pending
        original.observe(objective(original.window_params()[0], target))
    restored = restore_learner(original.state(), SpsaConfig())
    assert type(restored) is HillClimber
    for learner in (original, restored):
        for _ in range(6):
            params, kind = learner.window_params()
            learner.observe(objective(params, target))
    np.testing.assert_array_equal(restored.theta, original.theta)
    assert restored.iteration == original.iteration == 5
    assert (restored.kind, restored.base_reward) == (original.kind, original.base_reward)


def test_a_state_a_learner_of_another_package_cannot_take_up_is_refused_naming_it(monkeypatch):
    """check_learner_state knows the built-in learners' fields only: a checkpoint of another
    learner that lacks one of its fields ended the module in a KeyError's traceback."""
    monkeypatch.setitem(LEARNERS, "hill", lambda theta, rng, _spsa: HillClimber(theta, rng))
    state = make_learner("hill", np.random.default_rng(7), SpsaConfig()).state()
    del state["trial"]
    with pytest.raises(ValueError, match=r"^its hill learner's state cannot be taken up \(KeyError: 'trial'\)$"):
        restore_learner(state, SpsaConfig())


def test_installed_learners_join_under_names_of_their_own_and_load_when_first_built(monkeypatch, caplog):
    """A broken package must not stop runs of the other learners, nor take a learner's name; a
    package is imported only for a learner of it that runs (a package may import this module
    first: loaded as this module was imported, it was left out, half imported)."""
    monkeypatch.setattr(learners, "LEARNERS", dict(learners.LEARNERS))
    group = learners.LEARNER_ENTRY_POINTS
    entries = [EntryPoint(name, value, group) for name, value in [
        ("still", "tests.unit.module_agent.test_learners:make_still"),
        ("spsa", "module_agent.learners:RandomSearchLearner"),
        ("Hill Climber", "tests.unit.module_agent.test_learners:make_still"),
        ("broken", "no_such_package_of_learners:make"),
        ("word", "module_agent.learners:LEARNER_ENTRY_POINTS"),
        ("misnamed", "tests.unit.module_agent.test_learners:make_misnamed"),
    ]]
    with caplog.at_level(logging.WARNING, logger="module_agent.learners"):
        learners.add_installed_learners(entries)
    assert [record.getMessage() for record in caplog.records] == [
        "the learner 'spsa' (module_agent.learners:RandomSearchLearner) is left out: the name is taken",
        "the learner 'Hill Climber' (tests.unit.module_agent.test_learners:make_still) is left out: a name must "
        f"match {learners.LEARNER_NAME.pattern}",
    ]
    assert set(learners.LEARNERS) == {"spsa", "random", "frozen", "still", "broken", "word", "misnamed"}
    assert learners.LEARNERS["spsa"] is SpsaLearner
    rng = np.random.default_rng(0)
    assert learners.make_learner("still", rng, SpsaConfig()).name == "still"
    with pytest.raises(ValueError, match=r"the learner 'broken' \(no_such_package_of_learners:make\) cannot be "
                                         "loaded: ModuleNotFoundError: No module named 'no_such_package_of_learners'"):
        learners.make_learner("broken", rng, SpsaConfig())
    with pytest.raises(ValueError, match="the learner 'word' .* is 'roombots.learners', no factory of learners"):
        learners.make_learner("word", rng, SpsaConfig())
    with pytest.raises(ValueError, match="the learner 'misnamed' builds a learner named 'frozen': its class's name "
                                         "must be 'misnamed'"):
        learners.make_learner("misnamed", rng, SpsaConfig())


class StillLearner(FrozenLearner):
    name = "still"


def make_still(theta, rng, spsa):
    return StillLearner(theta, rng)


def make_misnamed(theta, rng, spsa):
    return FrozenLearner(theta, rng)


@pytest.mark.parametrize("metadata, package", [
    ("Metadata-Version: 2.1\nName: hill-plugin\nVersion: 0.2\n", {"name": "hill-plugin", "version": "0.2"}),
    ("Metadata-Version: 2.1\nVersion: 0.2\n", None),  # no Name: importlib cannot name it (was a key None in the JSON)
])
def test_an_installed_learner_is_known_by_its_package_name_and_version(metadata, package, monkeypatch, tmp_path):
    """config.json records them (learner_package): the package's code decides the run's bits."""
    monkeypatch.setattr(learners, "LEARNERS", dict(learners.LEARNERS))
    monkeypatch.setattr(learners, "_PACKAGE_OF_LEARNER", {})
    info = tmp_path / "hill_plugin-0.2.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(metadata)
    (info / "entry_points.txt").write_text(
        f"[{learners.LEARNER_ENTRY_POINTS}]\nstill = tests.unit.module_agent.test_learners:make_still\n")
    [dist] = importlib.metadata.distributions(path=[str(tmp_path)])
    learners.add_installed_learners(dist.entry_points)
    assert learners.learner_package("still") == package
    assert learners.learner_package("spsa") is None
