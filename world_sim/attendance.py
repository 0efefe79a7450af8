"""Whose set-points the world process waits for: the latest set-points of each module, and
which modules have failed (their process died or stopped answering). No IO."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from bus.schema import SetPoints


class Attendance:
    def __init__(self) -> None:
        self.latest: dict[str, SetPoints] = {}
        self.failed: set[str] = set()
        self.due_from: dict[str, int] = {}
        """module -> the first tick it owes set-points for, while it has sent none (0 unless
        attached later)."""

    def receive(self, message: SetPoints) -> None:
        """Take a module's set-points; ValueError for a tick it has newer or the same of (a
        copy, or one held up on the way), which would make the module look late, or replace
        the set-points the world applies with whichever came last."""
        latest = self.latest.get(message.module)
        if latest is not None and message.tick <= latest.tick:
            raise ValueError(f"set-points of {message.module} for tick {message.tick} after those for tick {latest.tick}")
        self.latest[message.module] = message

    def late(self, modules: Iterable[str], tick: int) -> list[str]:
        """The modules, of those not failed, without set-points for ``tick`` yet."""
        return [m for m in modules
                if m not in self.failed and (m not in self.latest or self.latest[m].tick < tick)]

    def overdue(self, modules: Iterable[str], released_at_s: Sequence[float], released: int,
                now_s: float, limit_s: float) -> list[str]:
        """The modules, of those not failed, that have not answered a tick released more than
        ``limit_s`` before ``now_s``: how a world that waits for nobody (realtime) tells a hung
        module from one that runs behind. released_at_s[k]: when tick k was released (s);
        released: the latest tick released."""
        overdue = []
        for m in modules:
            first_unanswered = self.latest[m].tick + 1 if m in self.latest else self.due_from.get(m, 0)
            if (m not in self.failed and first_unanswered <= released
                    and now_s - released_at_s[first_unanswered] > limit_s):
                overdue.append(m)
        return overdue

    def expect(self, module: str, tick: int) -> None:
        """A module attached at ``tick``: it owes set-points from then on."""
        self.due_from[module] = tick

    def all_failed(self, modules: Iterable[str]) -> bool:
        """Whether every one of ``modules`` has failed (none left to wait for)."""
        return self.failed.issuperset(modules)

    def fail(self, module: str) -> bool:
        """Mark a module failed; False if it already was. Its set-points so far are dropped:
        only set-points that arrive after the failure can bring it back."""
        if module in self.failed:
            return False
        self.failed.add(module)
        self.latest.pop(module, None)
        return True

    def rejoining(self, tick: int) -> list[str]:
        """Failed modules with set-points for ``tick`` or later, now no longer failed (sorted)."""
        back = sorted(m for m in self.failed if m in self.latest and self.latest[m].tick >= tick)
        self.failed.difference_update(back)
        return back

    def forget(self, module: str) -> None:
        """A module taken out of the robot."""
        self.latest.pop(module, None)
        self.failed.discard(module)
        self.due_from.pop(module, None)

    def targets(self) -> dict[str, tuple[float, ...]]:
        """module -> its latest joint targets (rad), for the modules not failed."""
        return {m: message.angles_rad for m, message in self.latest.items() if m not in self.failed}
