"""The line `roombots run` ends with: the run's directory and its figures, in words that read right."""

from __future__ import annotations

from launch.cli import main
from launch.config import WINDOWS_PER_ITERATION
from reward_broadcaster.core import RewardConfig


def test_a_run_of_one_iteration_says_one_iteration(tmp_path, capsys):
    out = tmp_path / "run"
    duration_s = WINDOWS_PER_ITERATION * RewardConfig.window_s
    assert main(["run", "--engine", "inproc", "--no-progress", "--duration", str(duration_s), "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(f"{out}: online velocity ") and ", 1 iteration, " in line and "x real time" in line
