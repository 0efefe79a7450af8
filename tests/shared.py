"""Helpers that tests of several folders use."""

from __future__ import annotations

from pathlib import Path


class FakeClock:
    """A stand-in for time.monotonic or time.perf_counter: it reads now_s, which moves only when
    a test (or a fake that stands for waiting) sets it."""

    def __init__(self):
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def running(pid: int) -> bool:
    """Whether process pid exists and has not ended: a zombie has (who reaps an orphan is the
    container's PID 1's business)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False
