"""A run's resolved settings: everything needed to reproduce it, with units in the names."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass, field

from bus.schema import MAX_TICKS
from bus.validate import finite_number
from module_agent.cpg import CpgConfig
from module_agent.learners import LEARNERS, WINDOWS_PER_ITERATION, SpsaConfig, starts_iteration
from module_agent.settings import ControllerSettings
from reward_broadcaster.core import RewardConfig, ticks_in, window_ticks
from world_sim.morphology import Morphology
from world_sim.morphosis import Change, first_repeat, morphologies
from world_sim.world import WorldConfig

ENGINES = ("inproc", "zenoh")


def completed_iteration(window: int) -> int | None:
    """The iteration whose estimate θ the start of ``window`` reports, if it starts a new one
    (both engines write theta.csv's rows at these windows)."""
    if window > 0 and starts_iteration(window):
        return window // WINDOWS_PER_ITERATION
    return None


@dataclass(frozen=True)
class Failure:
    """Module ``module`` fails (joints locked at their initial angles) at ``time_s``."""

    module: str
    time_s: float

    @classmethod
    def parse(cls, text: str) -> Failure:
        match = re.fullmatch(r"([A-Za-z0-9_-]+)@([0-9.eE+-]+)", text)
        if not match:
            raise ValueError(f"--fail must look like MODULE@SECONDS, got {text!r}")
        return cls(match.group(1), _event_time("--fail", match.group(2), zero_allowed=True))


@dataclass(frozen=True)
class Morphosis:
    """At ``time_s`` module ``module`` is attached by its ``a.end`` connector to ``parent``
    ("module.half.face", kind "attach") or detached and taken away (kind "detach", parent None).
    It takes effect at the first iteration start at or after ``time_s`` (see RunConfig.morphosis_tick)."""

    kind: str
    module: str
    time_s: float
    parent: str | None = None

    ATTACH = re.compile(r"([A-Za-z0-9_-]+):([A-Za-z0-9_-]+\.[ab]\.[a-z]+)@([0-9.eE+-]+)")
    DETACH = re.compile(r"([A-Za-z0-9_-]+)@([0-9.eE+-]+)")

    @classmethod
    def parse_attach(cls, text: str) -> Morphosis:
        match = cls.ATTACH.fullmatch(text)
        if not match:
            raise ValueError(f"--attach must look like MODULE:PARENT.HALF.FACE@SECONDS (e.g. extra:spine.a.left@40), got {text!r}")
        return cls("attach", match.group(1), _event_time("--attach", match.group(3)), match.group(2))

    @classmethod
    def parse_detach(cls, text: str) -> Morphosis:
        match = cls.DETACH.fullmatch(text)
        if not match:
            raise ValueError(f"--detach must look like MODULE@SECONDS, got {text!r}")
        return cls("detach", match.group(1), _event_time("--detach", match.group(2)))


def _event_time(option: str, text: str, zero_allowed: bool = False) -> float:
    """The time (s) of an option's MODULE@SECONDS; ValueError naming the option."""
    try:
        time_s = float(text)
    except ValueError:
        raise ValueError(f"{option} time must be a number of seconds, got {text!r}") from None
    if not math.isfinite(time_s):
        raise ValueError(f"{option} time must be a finite number of seconds, got {text}")
    if not (time_s >= 0 if zero_allowed else time_s > 0):
        raise ValueError(f"{option} time must be {'>=' if zero_allowed else '>'} 0 seconds, got {text}")
    return time_s


@dataclass(frozen=True)
class RunConfig:
    robot: str = "type1"
    learner: str = "spsa"
    duration_s: float = 2000.0
    seed: int = 0
    engine: str = "inproc"
    failures: tuple[Failure, ...] = ()
    freeze_on_fail: bool = False
    cpg: CpgConfig = field(default_factory=CpgConfig)
    spsa: SpsaConfig = field(default_factory=SpsaConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    initial_theta: dict[str, tuple[float, ...]] | None = None
    """Scaled θ to start each named module's learner at (default: 0.5 everywhere)."""
    morphosis: tuple[Morphosis, ...] = ()
    """Modules attached and detached while the robot runs, kept in the order they are made: of
    their times, attachments first at equal times (so a module can plug into one attached then)."""

    def __post_init__(self) -> None:
        made_in_order = sorted(self.morphosis, key=lambda change: (change.time_s, change.kind != "attach"))
        object.__setattr__(self, "morphosis", tuple(made_in_order))
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {', '.join(LEARNERS)}, got {self.learner!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"seed must be an integer >= 0, got {self.seed}")
        if not (finite_number(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        window_ticks(self.reward, self.control_period_s)
        if self.n_windows < 1:
            raise ValueError(f"duration_s must hold at least one {self.reward.window_s} s window, got {self.duration_s}")
        if self.n_ticks > MAX_TICKS:
            raise ValueError(f"duration_s must be at most {MAX_TICKS * self.control_period_s:g} s ({MAX_TICKS:.0e} "
                             f"control ticks), got {self.duration_s:g}")

    @property
    def control_period_s(self) -> float:
        return self.world.control_period_s

    @property
    def ticks_per_window(self) -> int:
        return ticks_in(self.reward.window_s, self.control_period_s, "window_s")

    @property
    def n_windows(self) -> int:
        """Whole reward windows in the run (the duration is rounded down to a window)."""
        return int(math.floor(self.duration_s / self.reward.window_s + 1e-9))

    @property
    def final_iteration(self) -> int:
        """The iteration that theta.csv's last rows (θ at the end of the run) belong to. A run of
        an odd number of windows ends inside an iteration: its last window (SPSA's θ + cΔ,
        or a random draw that may be the best so far) counts as an iteration of its own, so
        that no iteration has two sets of rows."""
        return -(-self.n_windows // WINDOWS_PER_ITERATION)

    @property
    def n_ticks(self) -> int:
        return self.n_windows * self.ticks_per_window

    def failure_tick(self, failure: Failure) -> int:
        return math.ceil(failure.time_s / self.control_period_s - 1e-9)

    def morphosis_tick(self, change: Morphosis) -> int:
        """The tick of the first iteration start at or after the change's time: a module
        joins or leaves between two SPSA iterations, so all modules' perturbations stay in step.
        Never tick 0 (a time within the rounding's 1e-9 of it): the robot starts as its file is."""
        per_iteration = WINDOWS_PER_ITERATION * self.ticks_per_window
        return max(1, math.ceil(change.time_s / self.control_period_s / per_iteration - 1e-9)) * per_iteration

    def changes(self, morphology: Morphology) -> list[tuple[Change, Morphology]]:
        """Every change at its tick with the morphology after it, in order; ValueError or
        MorphologyError if one cannot be made or falls after the run's end."""
        changes = [Change(c.kind, c.module, self.morphosis_tick(c), c.parent) for c in self.morphosis]
        if repeat := first_repeat(changes):
            first, change = repeat
            raise ValueError(f"--{first.kind} {change.module} and --{change.kind} {change.module} both take effect at "
                             f"{change.tick * self.control_period_s:g} s, the same iteration start; "
                             f"give them times in different iterations")
        for change in changes:
            if change.tick >= self.n_ticks:
                raise ValueError(f"--{change.kind} {change.module} takes effect at "
                                 f"{change.tick * self.control_period_s:g} s, not before the run ends at "
                                 f"{self.n_ticks * self.control_period_s:g} s")
        return list(zip(changes, morphologies(morphology, changes)))

    def differences(self, recorded: dict, ignore: frozenset[str] = frozenset()) -> list[str]:
        """Settings in which a recorded config (``to_dict()`` of another run, maybe written by
        an older version without some settings) differs from this one, except ``ignore``."""
        mine = json.loads(json.dumps(self.to_dict()))
        recorded = json.loads(json.dumps(recorded))
        defaults = json.loads(json.dumps(RunConfig().to_dict()))
        return sorted(
            k for k in set(mine) | set(recorded)
            if k not in ignore and recorded.get(k, defaults.get(k)) != mine.get(k, defaults.get(k))
        )

    @property
    def freeze_at_window(self) -> int | None:
        """First window run frozen when --freeze-on-fail: the one starting at or after the first
        failure's tick (its time rounded as failure_tick rounds it)."""
        if not (self.freeze_on_fail and self.failures):
            return None
        first_tick = min(self.failure_tick(f) for f in self.failures)
        return -(-first_tick // self.ticks_per_window)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def controller_settings(self) -> ControllerSettings:
        return ControllerSettings(
            learner=self.learner, seed=self.seed, ticks_per_window=self.ticks_per_window,
            control_period_s=self.control_period_s, cpg=self.cpg, spsa=self.spsa,
            freeze_at_window=self.freeze_at_window, initial_theta=self.initial_theta,
        )


def settings_missing_from(recorded: dict) -> list[str]:
    """Dotted names of the settings that ``recorded`` (config.json's "run") lacks, as a
    config.json written by an older version does: reading it gives them today's defaults."""

    def missing(defaults: dict, found: dict, prefix: str):
        for key, value in defaults.items():
            if key not in found:
                yield prefix + key
            elif isinstance(value, dict) and isinstance(found[key], dict):
                yield from missing(value, found[key], f"{prefix}{key}.")

    return list(missing(RunConfig().to_dict(), recorded, ""))


def default_perturbation_c(n_modules: int) -> float:
    """The paper's c: 0.025 suits Type 1 (5 modules); Type 2 (6 modules) needs 0.05."""
    return 0.025 if n_modules <= 5 else 0.05

