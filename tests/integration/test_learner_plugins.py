"""A learner of another installed package (an entry point of the group roombots.learners)
is a --learner choice in every process of a run: the zenoh engine's modules find it as the
launcher does, and give the in-process run's bits. A learner put into LEARNERS by hand
reached the in-process engine only, and every module process of a zenoh run then refused
the run's settings."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from module_agent.learners import LEARNER_ENTRY_POINTS
from reward_broadcaster.core import RewardConfig
from tests.integration.conftest import PATIENT
from tests.integration.test_zenoh_engine import fail_alike_in_both_engines
from tests.shared import assert_same_run

HILL = textwrap.dedent('''
    """A (1+1) hill climber: each window tries a Gaussian step from the best θ so far."""

    import numpy as np

    from module_agent.learners import Learner


    class Hill(Learner):
        name = "hill"

        def __init__(self, theta, rng):
            super().__init__(theta, rng)
            self.best = None
            self.trial = self.theta.copy()

        def window_params(self):
            self.trial = np.clip(self.theta + self.rng.normal(0.0, 0.05, self.theta.size), 0.0, 1.0)
            return self.trial.copy(), "hill"

        def observe(self, reward_m_s):
            if self.best is None or reward_m_s > self.best:
                self.best, self.theta = float(reward_m_s), self.trial.copy()
            self.iteration += 1

        def state(self):
            return {**super().state(), "best": self.best, "trial": self.trial.tolist()}

        def load_state(self, state):
            super().load_state(state)
            self.best, self.trial = state["best"], np.array(state["trial"])


    def make_hill(theta, rng, spsa):
        return Hill(theta, rng)


    class Stumbling(Hill):
        """A learner with a bug that shows on its second reward: it raises."""

        name = "stumbling"

        def observe(self, reward_m_s):
            super().observe(reward_m_s)
            if self.iteration == 2:
                self.stumble()

        def stumble(self):
            raise KeyError("best")


    class Wandering(Stumbling):
        """Its bug: the estimate leaves [0, 1]."""

        name = "wandering"

        def stumble(self):
            self.theta = self.theta + 1.0


    class Hoarding(Hill):
        """Its bug: from its first update on, its state holds a NumPy integer, which no
        checkpoint's JSON can hold (the in-process engine writes none)."""

        name = "hoarding"

        def state(self):
            return {**super().state(), "best_at": np.int64(self.iteration)} if self.iteration else super().state()


    def make_stumbling(theta, rng, spsa):
        return Stumbling(theta, rng)


    def make_wandering(theta, rng, spsa):
        return Wandering(theta, rng)


    def make_hoarding(theta, rng, spsa):
        return Hoarding(theta, rng)
''')


@pytest.fixture
def plugin_env(tmp_path):
    """The environment of a host where a package with the learner 'hill' is installed."""
    site = tmp_path / "site"
    (site / "hill_plugin-0.1.dist-info").mkdir(parents=True)
    (site / "hill_plugin.py").write_text(HILL)
    (site / "hill_plugin-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: hill-plugin\nVersion: 0.1\n")
    (site / "hill_plugin-0.1.dist-info" / "entry_points.txt").write_text(
        f"[{LEARNER_ENTRY_POINTS}]\nhill = hill_plugin:make_hill\nstumbling = hill_plugin:make_stumbling\n"
        "wandering = hill_plugin:make_wandering\nhoarding = hill_plugin:make_hoarding\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH")]))}


def test_an_installed_learner_runs_alike_in_both_engines(roombots, tmp_path, plugin_env):
    duration = str(4 * RewardConfig.window_s)
    runs = {}
    for engine in ("inproc", "zenoh"):
        out = tmp_path / engine
        run = roombots.start("run", "--engine", engine, "--learner", "hill", "--seed", "3", "--duration", duration,
                             "--no-progress", "--out", str(out), env=plugin_env)
        _, stderr = run.communicate(timeout=180)
        assert run.returncode == 0, stderr
        runs[engine] = out
    rewards = (runs["inproc"] / "rewards.csv").read_text()
    assert [line.rsplit(",", 1)[1] for line in rewards.splitlines()[1:]] == ["hill"] * 4
    assert_same_run(runs["zenoh"], runs["inproc"])
    for out in runs.values():  # its code decides the bits as this project's does
        recorded = json.loads((out / "config.json").read_text())
        assert recorded["learner_package"] == {"name": "hill-plugin", "version": "0.1"}


@pytest.mark.parametrize("learner, windows, problem", [
    ("stumbling", 4, "learner 'stumbling' failed in observe (hill_plugin.py:49): KeyError: 'best'"),
    ("wandering", 2, "learner 'wandering', window 1: its estimate θ after observe must lie in [0, 1]"),
    ("hoarding", 4, "learner 'hoarding', window 2: its state() is no plain JSON, as a checkpoint needs: "
                    "Object of type int64 is not JSON serializable"),
])
def test_a_learner_that_fails_ends_the_run_alike_in_both_engines(roombots, tmp_path, plugin_env, learner, windows,
                                                                  problem):
    """In the zenoh engine every module process died of it, each was locked as a fault, and the
    run ended `completed`, its rewards unreported; in the in-process one it was a traceback.
    Before the Halt message, each module process exited with it, the world locked each as lost,
    and the launcher named the first module in its own order. The wandering learner fails on
    the run's last reward, which no next window checked. The hoarding one stopped every module
    process at its checkpoint, and the run ended `completed`."""
    stderrs = fail_alike_in_both_engines(roombots, tmp_path, "--learner", learner, "--duration",
                                         str(windows * RewardConfig.window_s), zenoh_options=PATIENT, env=plugin_env)
    for engine, stderr in stderrs.items():
        assert problem in stderr and "Traceback" not in stderr, stderr
        assert len((tmp_path / engine / "rewards.csv").read_text().splitlines()) >= 3, "the windows before are kept"


def test_the_installed_learner_is_a_choice_of_run(plugin_env):
    shown = subprocess.run([sys.executable, "-m", "launch", "run", "--help"], env=plugin_env, capture_output=True,
                           text=True, timeout=60)
    assert "{spsa,random,frozen,hill,stumbling,wandering,hoarding}" in shown.stdout


def test_a_learners_package_may_import_the_learners_first(plugin_env):
    """Its own tests import it first: loaded as module_agent.learners was imported (by the
    package's own import), the learner was left out, half imported."""
    shown = subprocess.run([sys.executable, "-c", "import hill_plugin, numpy\n"
                            "from module_agent.learners import SpsaConfig, make_learner\n"
                            "print(make_learner('hill', numpy.random.default_rng(0), SpsaConfig()).name)"],
                           env=plugin_env, capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0 and shown.stdout == "hill\n", shown.stderr
