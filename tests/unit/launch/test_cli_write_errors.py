"""A run that cannot write its files (a full disk, say) ends with a one-line error and exit
code 1, and an error while closing them never hides the error that stopped the run."""

from __future__ import annotations

import errno
import json

from launch.cli import main
from launch.recorder import RunRecorder
from reward_broadcaster.core import RewardConfig

RUN = ["run", "--engine", "inproc", "--no-progress", "--duration", str(4 * RewardConfig.window_s)]


def disk_full_after(monkeypatch, method: str, calls: int) -> None:
    """Make RunRecorder.<method> fail as a full disk does from its ``calls``-th call on."""
    original, count = getattr(RunRecorder, method), [0]

    def failing(self, *args, **kwargs):
        count[0] += 1
        if count[0] >= calls:
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(RunRecorder, method, failing)


def test_a_full_disk_ends_the_run_with_a_one_line_error(tmp_path, monkeypatch, capsys):
    disk_full_after(monkeypatch, "reward", calls=3)
    out = tmp_path / "full"
    assert main([*RUN, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"error: [Errno 28] No space left on device; results up to then are in {out}" in err
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["windows"] == 2


def test_a_failing_close_does_not_hide_the_interrupt(tmp_path, monkeypatch, capsys):
    disk_full_after(monkeypatch, "reward", calls=2)
    monkeypatch.setattr(RunRecorder, "reward", _interrupting(RunRecorder.reward))
    disk_full_after(monkeypatch, "close", calls=1)
    out = tmp_path / "interrupted"
    assert main([*RUN, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "summary.json not written: [Errno 28] No space left on device" in err
    assert f"interrupted; results so far are in {out}" in err


def _interrupting(reward):
    """RunRecorder.reward that turns the full disk it meets into a Ctrl-C, as a user would press it."""

    def interrupting(self, *args, **kwargs):
        try:
            return reward(self, *args, **kwargs)
        except OSError:
            raise KeyboardInterrupt from None

    return interrupting

