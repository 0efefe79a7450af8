"""`roombots run`'s progress bar shares stderr with the launcher's log lines, among them the
commands it prints for processes to start by hand: each line must stand on a line of its own."""

from __future__ import annotations

import io
import re
import subprocess
import sys

from launch.cli import LOG_BAR_INTERVAL_S, ProgressBar, whole_seconds
from launch.recorder import REWARD_COLUMNS, THETA_COLUMNS, RunRecorder
from reward_broadcaster.core import RewardConfig

LOGS_DURING_THE_RUN = """
import logging, sys
import launch.inproc
from launch.cli import main

real_run = launch.inproc.run_inproc

def run_that_logs(*args, **kwargs):
    logging.getLogger("launch.distributed").warning("waiting for module spine: python3 -m module_agent")
    return real_run(*args, **kwargs)

launch.inproc.run_inproc = run_that_logs
sys.exit(main(sys.argv[1:]))
"""


def test_a_log_line_during_a_run_is_written_above_the_bar_not_after_it(tmp_path):
    done = subprocess.run([sys.executable, "-c", LOGS_DURING_THE_RUN, "run", "--engine", "inproc", "--duration",
                           str(2 * RewardConfig.window_s), "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    [line] = [line for line in done.stderr.split("\n") if "waiting for module spine" in line]
    shown = line.split("\r")[-1]  # what the terminal shows of that line: the text after its last carriage return
    assert re.match(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} WARNING ", shown), f"the bar begins the line: {shown!r}"
    assert done.stderr.count("sim ") >= 2, "the bar is drawn"


def test_the_bar_counts_the_simulated_seconds_reached():
    """round() showed the window ends 2.5, 5, 7.5, 10, 12.5 s as 2, 5, 8, 10, 12."""
    assert [whole_seconds(2.5 * k) for k in range(1, 6)] == [2, 5, 7, 10, 12]
    assert whole_seconds(0.1 + 0.2 + 0.7 - 1e-15) == 1


def test_a_branch_s_bar_shows_the_best_of_the_run_it_continues_as_its_summary_does(tmp_path):
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    recorder.restore_files({"rewards.csv": ",".join(REWARD_COLUMNS) + "\n0,2.5,0.3,plus\n1,5.0,0.2,minus\n",
                            "theta.csv": ",".join(THETA_COLUMNS) + "\n", "events.jsonl": ""})
    bar = ProgressBar(10.0, enabled=False)
    recorder.reward(2, 7.5, 0.1, "plus")
    bar(recorder)
    assert "latest  10.0 cm/s best  30.0 cm/s" in bar.bar.postfix
    assert recorder.close()["best_velocity_cm_s"] == 30.0


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_bar_is_redrawn_every_30_s_only_into_a_log_file_or_pipe(monkeypatch):
    """Each redraw there adds a line's worth of text: thousands of characters a minute."""
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    bar = ProgressBar(10.0, enabled=True).bar
    assert (bar.mininterval, bar.maxinterval) == (LOG_BAR_INTERVAL_S, LOG_BAR_INTERVAL_S) == (30.0, 30.0)
    monkeypatch.setattr(sys, "stderr", Terminal())
    bar = ProgressBar(10.0, enabled=True).bar
    assert (bar.mininterval, bar.maxinterval) == (0.1, 10.0)  # tqdm's own
