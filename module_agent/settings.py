"""What a module needs to know to run, besides its id and its neighbours."""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field

import numpy as np

from module_agent.controller import ModuleController
from module_agent.cpg import CpgConfig
from bus.validate import count, positive, require, require_count
from module_agent.learners import LEARNERS, SpsaConfig, make_learner


def module_rng(seed: int, module_id: str) -> np.random.Generator:
    """The module's own random stream, derived from the run's root seed and its id only,
    so it does not depend on which other modules exist or on where the module runs."""
    sequence = np.random.SeedSequence(entropy=seed, spawn_key=(_stream_key(module_id),))
    return np.random.default_rng(sequence)


def _stream_key(module_id: str) -> int:
    return zlib.crc32(module_id.encode())


def sharing_a_stream(module_ids) -> tuple[str, str] | None:
    """Two of the ids whose modules would draw the same random stream (their keys, CRC-32s
    of the ids, collide: "plumless" and "buckeroo", say), or None if every id has its own."""
    seen: dict[int, str] = {}
    for module_id in sorted(module_ids):
        other = seen.setdefault(_stream_key(module_id), module_id)
        if other != module_id:
            return other, module_id
    return None


@dataclass(frozen=True)
class ControllerSettings:
    """learner: a name in module_agent.learners.LEARNERS ("spsa", "random", "frozen"). seed: the run's root seed.
    ticks_per_window: control ticks per reward window. control_period_s: tick length (s).
    freeze_at_window: first window run with the learner frozen (None: never).
    initial_theta: scaled θ ∈ [0, 1]⁹ to start a module's learner at, by module id
    (None, or a module not named: θ = 0.5), e.g. to re-evaluate a learned gait."""

    learner: str
    seed: int
    ticks_per_window: int
    control_period_s: float
    cpg: CpgConfig = field(default_factory=CpgConfig)
    spsa: SpsaConfig = field(default_factory=SpsaConfig)
    freeze_at_window: int | None = None
    initial_theta: dict[str, tuple[float, ...]] | None = None

    def __post_init__(self) -> None:  # read from the world's settings reply, which may be anything
        if not (isinstance(self.learner, str) and self.learner in LEARNERS):
            raise ValueError(f"learner must be one of {', '.join(LEARNERS)}, got {self.learner!r}")
        require_count("seed", self.seed)
        if not (count(self.ticks_per_window) and self.ticks_per_window >= 1):
            raise ValueError(f"ticks_per_window must be an integer >= 1, got {self.ticks_per_window!r}")
        if not (self.freeze_at_window is None or count(self.freeze_at_window)):
            raise ValueError(f"freeze_at_window must be null or an integer >= 0, got {self.freeze_at_window!r}")
        require(self, ("control_period_s",), positive, "> 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ControllerSettings:
        return cls(**{**data, "cpg": CpgConfig(**data["cpg"]), "spsa": SpsaConfig(**data["spsa"])})


def build_controller(module_id: str, neighbours: list[str], settings: ControllerSettings) -> ModuleController:
    theta = (settings.initial_theta or {}).get(module_id)
    learner = make_learner(settings.learner, module_rng(settings.seed, module_id), settings.spsa,
                           theta=None if theta is None else np.array(theta, dtype=float))
    return ModuleController(
        module_id, neighbours, settings.cpg, learner, settings.ticks_per_window,
        settings.control_period_s, settings.freeze_at_window,
    )
