"""Morphosis: modules attached to and detached from a robot while it runs.

A change happens at a control tick: after the physics that leads to the tick and before the
modules' set-points of that tick, so an attached module's first set-points are those of its
tick and a detached module's last are those of the tick before.
"""

from __future__ import annotations

from dataclasses import dataclass

from world_sim.morphology import Morphology

KINDS = ("attach", "detach")


@dataclass(frozen=True)
class Change:
    """kind "attach": ``module`` (new) plugs by its a.end connector into ``parent``
    ("module.half.face"); kind "detach": ``module`` is unplugged and taken away."""

    kind: str
    module: str
    tick: int
    parent: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"a change's kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if (self.parent is None) != (self.kind == "detach"):
            raise ValueError(f"an attachment needs a parent connector and a detachment none, got {self}")

    def apply(self, morphology: Morphology) -> Morphology:
        """The morphology after this change (MorphologyError if it cannot be made)."""
        if self.kind == "attach":
            return morphology.with_attached(self.module, self.parent)
        return morphology.without(self.module)

    @property
    def event(self) -> str:
        return f"module_{self.kind}ed"


def morphologies(morphology: Morphology, changes: list[Change]) -> list[Morphology]:
    """The robot after each change, in order."""
    shapes = []
    for change in changes:
        morphology = change.apply(morphology)
        shapes.append(morphology)
    return shapes


def first_repeat(changes: list[Change]) -> tuple[Change, Change] | None:
    """The first two changes of one module at one tick, which could be made in either order."""
    earlier: dict[tuple[str, int], Change] = {}
    for change in changes:
        first = earlier.setdefault((change.module, change.tick), change)
        if first is not change:
            return first, change
    return None


def by_tick(changes: list[tuple[Change, Morphology]]) -> dict[int, list[tuple[Change, Morphology]]]:
    """(change, robot after it) grouped by tick, in order: several changes can share an iteration start."""
    grouped: dict[int, list[tuple[Change, Morphology]]] = {}
    for change, shape in changes:
        grouped.setdefault(change.tick, []).append((change, shape))
    return grouped


def change_event(change: Change, morphology: Morphology) -> dict:
    """The fields of the change's event, ``morphology`` being the robot after it: the
    neighbour graph from then on lets a trace check follow the links (both engines record it)."""
    fields = {"module": change.module, "tick": change.tick, "neighbours": morphology.neighbours()}
    return {**fields, "parent": change.parent} if change.kind == "attach" else fields
