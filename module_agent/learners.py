"""Learners over a module's nine scaled open parameters (paper §3.3).

A learner is driven one reward window at a time: ``window_params()`` gives the scaled
parameters to run during the coming window and what kind of measurement it is;
``observe(reward)`` reports the reward (m/s) measured for it. In a robot, the controller
first tells it the window's index (``align``). All learners work on θ in
[0, 1]^9 and keep their own random generator, so that nothing but the reward is shared.

A new learner is a subclass of ``Learner`` with its own ``name`` (the --learner choice), the
methods above (its window kinds are lower-case words, bus.schema.WINDOW_KIND, as rewards.csv
records them, but not bus.schema.UNREPORTED), and ``state``/``load_state`` for whatever it
keeps beyond θ, the iteration and the random stream (a restarted module resumes from them;
``state`` gives plain JSON values, ``load_state`` gets them back from a file, and raises
KeyError, TypeError or ValueError for what it cannot take). A learner that raises in a window,
or gives a kind, θ or state outside these, ends the run
(module_agent.controller.LearnerFailed). A factory of it in this module's ``LEARNERS`` makes it
a choice of ``roombots run --learner`` in both engines. Every process of a run (the launcher,
each module, on any host) builds ``LEARNERS`` on its own, so a learner of another package is
declared as an entry point of the group ``roombots.learners`` in that package's pyproject.toml,
``hill = "my_package.hill:make_hill"``, where ``make_hill(theta, rng, spsa)`` returns the
learner, and each process finds it wherever that package is installed
(``add_installed_learners``). A factory put into ``LEARNERS`` by hand reaches the in-process
engine only.
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from bus.schema import MESSAGE_COUNT_LIMIT
from bus.validate import finite_number, positive, require, require_count
from module_agent.cpg import N_PARAMS

logger = logging.getLogger(__name__)

WINDOWS_PER_ITERATION = 2
"""One SPSA iteration is a θ + cΔ window and a θ − cΔ window; random search and frozen runs
are counted in the same iterations so that the time axes agree."""


def starts_iteration(window: int) -> bool:
    """Whether robot window ``window`` (0, 1, ...) is the first of an iteration: SPSA's plus window."""
    return window % WINDOWS_PER_ITERATION == 0


@dataclass(frozen=True)
class SpsaConfig:
    """SPSA gains (eqs. 4–6) for a reward in m/s.

    gain_a: a, step per unit of gradient (scaled units per (m/s)). The paper's a = 0.00015
    names no unit. Read in cm/s it is 0.015 here, and Type 1 was still rising at 2000 s
    (the paper's converged in about 600 s); read in mm/s (0.15) learning is a random walk at
    the ε cap. 0.03 (twice the cm/s reading) learned fastest of 0.015, 0.03 and 0.05 on
    Type 1's seeds 0–4, where it was chosen; on other seeds it learns within their noise of
    0.015 (docs/tuning.md).
    perturbation_c: c, perturbation size in scaled units (paper: 0.025 Type 1, 0.05 Type 2).
    max_step: ε, largest change of one parameter per iteration, scaled units (5 % of range).
    """

    gain_a: float = 0.03
    perturbation_c: float = 0.025
    max_step: float = 0.05

    def __post_init__(self) -> None:
        require(self, ("gain_a", "perturbation_c", "max_step"), positive, "> 0")
        if self.perturbation_c >= 0.5:
            raise ValueError(f"perturbation_c must be < 0.5, got {self.perturbation_c}")


def checked_theta(theta, name: str = "theta") -> np.ndarray:
    """θ as a new float array; ValueError (TypeError for what is no numbers) naming it ``name``
    unless it is N_PARAMS numbers in [0, 1]."""
    theta = np.array(theta, dtype=float)
    if theta.shape != (N_PARAMS,):
        raise ValueError(f"{name} must have shape ({N_PARAMS},), got {theta.shape}")
    if not np.all((theta >= 0.0) & (theta <= 1.0)):
        raise ValueError(f"{name} must lie in [0, 1], got {theta.tolist()}")
    return theta


class Learner:
    """Common interface; ``theta`` is the current estimate (a float64 array of N_PARAMS values
    in [0, 1], as ``checked_theta`` makes it), ``iteration`` counts the rewards
    learnt from: SPSA's updates (one per pair of windows), the other learners' windows (a
    frozen learner made by ``freeze`` goes on from SPSA's count). The run's files count
    iterations from the windows instead (launch.config.completed_iteration)."""

    name = "learner"

    def __init__(self, theta: np.ndarray, rng: np.random.Generator):
        self.theta = checked_theta(theta)
        self.rng = rng
        self.iteration = 0

    def align(self, window: int) -> None:
        """Called by the controller before ``window_params`` with the robot's window index."""

    def window_params(self) -> tuple[np.ndarray, str]:
        raise NotImplementedError

    def observe(self, reward_m_s: float) -> None:
        raise NotImplementedError

    def state(self) -> dict:
        """Everything needed to resume this learner (plain JSON-able values)."""
        return {
            "name": self.name,
            "theta": self.theta.tolist(),
            "iteration": self.iteration,
            "rng": self.rng.bit_generator.state,
        }

    def load_state(self, state: dict) -> None:
        """Take up where the learner that wrote ``state()`` was (θ is given to the constructor)."""
        self.rng.bit_generator.state = state["rng"]
        self.iteration = int(state["iteration"])


class FrozenLearner(Learner):
    """Runs θ unchanged, no perturbation ("no adaptation")."""

    name = "frozen"

    def window_params(self) -> tuple[np.ndarray, str]:
        return self.theta.copy(), "frozen"

    def observe(self, reward_m_s: float) -> None:
        self.iteration += 1


class SpsaLearner(Learner):
    """SPSA climbing the reward: one iteration = a θ + cΔ window, then a θ − cΔ window.

    ĝ = (y⁺ − y⁻) / (2c) · Δ⁻¹,  Δθ = +a ĝ (the reward is maximised),
    θ ← clip(θ + sign(Δθ) · min(|Δθ|, ε), 0, 1).  Perturbed θ are clipped to [0, 1].

    On its own, a window without a reward (``observe`` not called) is run again. In a robot
    (``align``) the pairs are the robot's windows 2k (plus) and 2k + 1 (minus), so that modules
    which miss different rewards stay in step: a pair that lacks a reward is not learnt from.
    """

    name = "spsa"

    def __init__(self, theta: np.ndarray, rng: np.random.Generator, config: SpsaConfig):
        super().__init__(theta, rng)
        self.config = config
        self.delta = self._draw_delta()
        self.reward_plus: float | None = None
        self.kind = "plus"
        """The kind of the coming (or running) window."""
        self._aligned_to = -1
        """The robot window of the last ``align`` (-1: none yet, also after a restore, whose
        first window is never learnt from)."""

    def _draw_delta(self) -> np.ndarray:
        return self.rng.integers(0, 2, size=N_PARAMS).astype(float) * 2.0 - 1.0

    def align(self, window: int) -> None:
        kind = "plus" if starts_iteration(window) else "minus"
        if kind != self.kind or window != self._aligned_to + 1:
            # Half a pair, or a plus reward from an iteration before the windows this module
            # missed: of no use without its own minus window's reward.
            self.reward_plus = None
            self.kind = kind
        self._aligned_to = window

    def window_params(self) -> tuple[np.ndarray, str]:
        c = self.config.perturbation_c
        sign = 1.0 if self.kind == "plus" else -1.0
        return np.clip(self.theta + sign * c * self.delta, 0.0, 1.0), self.kind

    def observe(self, reward_m_s: float) -> None:
        if self.kind == "plus":
            self.reward_plus = float(reward_m_s)
            self.kind = "minus"
            return
        self.kind = "plus"
        if self.reward_plus is None:
            return  # a minus window whose plus reward never came
        c, eps = self.config.perturbation_c, self.config.max_step
        gradient = (self.reward_plus - float(reward_m_s)) / (2.0 * c) / self.delta
        step = self.config.gain_a * gradient
        self.theta = np.clip(self.theta + np.sign(step) * np.minimum(np.abs(step), eps), 0.0, 1.0)
        self.iteration += 1
        self.reward_plus = None
        self.delta = self._draw_delta()

    def state(self) -> dict:
        return {**super().state(), "delta": self.delta.tolist(), "reward_plus": self.reward_plus, "kind": self.kind}

    def load_state(self, state: dict) -> None:
        super().load_state(state)
        self.delta = np.array(state["delta"], dtype=float)
        self.reward_plus = state["reward_plus"]
        self.kind = state["kind"]


class RandomSearchLearner(Learner):
    """Fresh uniform θ every window; the estimate θ is the best one seen so far."""

    name = "random"

    def __init__(self, theta: np.ndarray, rng: np.random.Generator):
        super().__init__(theta, rng)
        self.best_reward = -np.inf
        self._current = self.theta.copy()

    def window_params(self) -> tuple[np.ndarray, str]:
        self._current = self.rng.random(N_PARAMS)
        return self._current.copy(), "random"

    def observe(self, reward_m_s: float) -> None:
        if reward_m_s > self.best_reward:
            self.best_reward = float(reward_m_s)
            self.theta = self._current.copy()
        self.iteration += 1

    def state(self) -> dict:
        return {**super().state(), "best_reward": self.best_reward, "current": self._current.tolist()}

    def load_state(self, state: dict) -> None:
        super().load_state(state)
        self.best_reward = float(state["best_reward"])
        self._current = np.array(state["current"], dtype=float)


LearnerFactory = Callable[[np.ndarray, np.random.Generator, SpsaConfig], Learner]
"""How LEARNERS builds a learner from θ, its random stream and the SPSA gains."""


LEARNERS: dict[str, LearnerFactory] = {
    SpsaLearner.name: SpsaLearner,
    RandomSearchLearner.name: lambda theta, rng, _spsa: RandomSearchLearner(theta, rng),
    FrozenLearner.name: lambda theta, rng, _spsa: FrozenLearner(theta, rng),
}
"""Every learner by name: how to build it from θ, its random stream and the SPSA gains."""


def make_learner(name: str, rng: np.random.Generator, spsa: SpsaConfig, theta: np.ndarray | None = None) -> Learner:
    """Build a learner of ``LEARNERS`` by name, starting at θ = 0.5 unless given."""
    if name not in LEARNERS:
        raise ValueError(f"learner must be one of {', '.join(LEARNERS)}, got {name!r}")
    learner = LEARNERS[name](np.full(N_PARAMS, 0.5) if theta is None else theta, rng, spsa)
    if not isinstance(learner, Learner):
        raise ValueError(f"the learner {name!r} builds a {type(learner).__name__}, no Learner")
    if learner.name != name:  # its checkpoints name it, and a restarted module rebuilds it by that name
        raise ValueError(f"the learner {name!r} builds a learner named {learner.name!r}: its class's name must be "
                         f"{name!r}")
    return learner


def check_scaled(name: str, value) -> None:
    """ValueError unless value, read back from a file, is N_PARAMS numbers in [0, 1] (a scaled θ)."""
    if not (isinstance(value, list) and len(value) == N_PARAMS
            and all(finite_number(v) and 0.0 <= v <= 1.0 for v in value)):
        raise ValueError(f"{name} must be {N_PARAMS} numbers in [0, 1]")


def check_learner_state(state) -> None:
    """ValueError naming what a ``Learner.state()`` read back from a file (a checkpoint) lacks
    or holds out of its range, before any learner is built from it."""
    if not isinstance(state, dict) or not isinstance(state.get("name"), str) or state["name"] not in LEARNERS:
        raise ValueError(f"learner must be a learner state of one of {', '.join(LEARNERS)}")
    check_scaled("learner.theta", state.get("theta"))
    require_count("learner.iteration", state.get("iteration"), MESSAGE_COUNT_LIMIT)
    try:
        np.random.default_rng().bit_generator.state = state.get("rng")
    except (TypeError, ValueError, KeyError, OverflowError):  # OverflowError: an int past 128 bits
        raise ValueError("learner.rng must be the state of a PCG64 random stream") from None
    if state["name"] == SpsaLearner.name:
        delta = state.get("delta")
        if not (isinstance(delta, list) and len(delta) == N_PARAMS and all(d in (-1.0, 1.0) for d in delta)):
            raise ValueError(f"learner.delta must be {N_PARAMS} values of ±1")
        if not (state.get("reward_plus") is None or finite_number(state.get("reward_plus"))):
            raise ValueError("learner.reward_plus must be a finite number or null")
        if state.get("kind") not in ("plus", "minus"):
            raise ValueError("learner.kind must be plus or minus")
    elif state["name"] == RandomSearchLearner.name:
        best = state.get("best_reward")
        if not (finite_number(best) or best == -math.inf):
            raise ValueError("learner.best_reward must be a finite number or -Infinity (none yet)")
        check_scaled("learner.current", state.get("current"))


def restore_learner(state: dict, spsa: SpsaConfig) -> Learner:
    """The learner that ``Learner.state()`` described, random stream included; ValueError for
    a state its ``load_state`` cannot take (check_learner_state checks the fields of the
    built-in learners only: a learner of another package reads its own)."""
    learner = make_learner(state["name"], np.random.default_rng(), spsa, np.array(state["theta"], dtype=float))
    try:
        learner.load_state(state)
    except (KeyError, TypeError, ValueError, OverflowError) as err:
        raise ValueError(f"its {state['name']} learner's state cannot be taken up ({type(err).__name__}: {err})") from None
    return learner


def freeze(learner: Learner) -> FrozenLearner:
    """A frozen learner at the current estimate θ_k (any pending perturbation is dropped)."""
    frozen = FrozenLearner(learner.theta, learner.rng)
    frozen.iteration = learner.iteration
    return frozen


LEARNER_ENTRY_POINTS = "roombots.learners"
"""The entry-point group through which installed packages add learners (add_installed_learners)."""
LEARNER_NAME = re.compile(r"[a-z][a-z0-9_-]{0,31}")
"""A learner's name: a --learner choice that reads as one word in config.json and messages."""


def add_installed_learners(entries: Iterable[importlib.metadata.EntryPoint] | None = None) -> None:
    """Add to LEARNERS the learners that installed packages declare as entry points of the group
    LEARNER_ENTRY_POINTS (``entries``: those, by default): each entry's name is its --learner
    choice, its object a factory as LEARNERS holds, imported only when a learner of it is
    first built (so a process imports no package of a learner it does not run, and a package
    may import this module first; `roombots run` builds the run's once before it starts).
    One whose name is no LEARNER_NAME or is taken is left out with a warning: a broken
    package must not stop runs of the other learners."""
    for entry in importlib.metadata.entry_points(group=LEARNER_ENTRY_POINTS) if entries is None else entries:
        if not LEARNER_NAME.fullmatch(entry.name) or entry.name in LEARNERS:
            why = "the name is taken" if entry.name in LEARNERS else f"a name must match {LEARNER_NAME.pattern}"
            logger.warning("the learner %r (%s) is left out: %s", entry.name, entry.value, why)
            continue
        LEARNERS[entry.name] = _loaded_when_used(entry)
        dist = getattr(entry, "dist", None)  # None for an EntryPoint made by hand
        if dist is not None and (name := dist.metadata.get("Name")):  # None: a METADATA without one
            _PACKAGE_OF_LEARNER[entry.name] = {"name": name, "version": dist.version}


_PACKAGE_OF_LEARNER: dict[str, dict[str, str]] = {}
"""An installed learner's distribution, its name and version, by learner name."""


def learner_package(name: str | None) -> dict[str, str] | None:
    """The name and version of the installed package that gives the learner ``name``, whose
    code decides a run's bits as this project's does; None for a learner of this project, or of
    a package that importlib cannot name."""
    return _PACKAGE_OF_LEARNER.get(name)


def _loaded_when_used(entry: importlib.metadata.EntryPoint) -> LearnerFactory:
    """A factory that imports the entry's own at its first call; ValueError if it cannot."""
    loaded = []

    def factory(theta: np.ndarray, rng: np.random.Generator, spsa: SpsaConfig) -> Learner:
        if not loaded:
            try:
                made = entry.load()
            except Exception as err:  # a package's import can fail in any way
                raise ValueError(f"the learner {entry.name!r} ({entry.value}) cannot be loaded: "
                                 f"{type(err).__name__}: {err}") from None
            if not callable(made):
                raise ValueError(f"the learner {entry.name!r} ({entry.value}) is {made!r}, no factory of learners")
            loaded.append(made)
        return loaded[0](theta, rng, spsa)

    return factory


# Once LEARNERS is there: the installed learners join it as this module is imported.
add_installed_learners()
