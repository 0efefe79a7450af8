"""Helpers that tests of several folders use."""

from __future__ import annotations

from pathlib import Path

from launch.inproc import RECORDED_FILES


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


def assert_same_run(run_dir: Path, reference_dir: Path, files: tuple[str, ...] = RECORDED_FILES) -> None:
    """The recorded files of two runs are byte-identical (the same run, whatever ran it)."""
    for name in files:
        assert (run_dir / name).read_bytes() == (reference_dir / name).read_bytes(), name
