"""Whose set-points the world process waits for: the latest set-points of each module, and
which modules have failed (their process died or stopped answering). No IO."""

from __future__ import annotations

from collections.abc import Iterable

from bus.schema import SetPoints


class Attendance:
    def __init__(self) -> None:
        self.latest: dict[str, SetPoints] = {}
        self.failed: set[str] = set()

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

    def targets(self) -> dict[str, tuple[float, ...]]:
        """module -> its latest joint targets (rad), for the modules not failed."""
        return {m: message.angles_rad for m, message in self.latest.items() if m not in self.failed}
