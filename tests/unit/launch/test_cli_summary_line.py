"""The line `roombots run` ends with: the run's directory and its figures, in words that read right."""

from __future__ import annotations

import json

from launch.cli import closing_warnings, duration_note, main, stopped_with
from launch.config import WINDOWS_PER_ITERATION, RunConfig
from reward_broadcaster.core import RewardConfig


def test_a_run_of_one_iteration_says_one_iteration(tmp_path, capsys):
    out = tmp_path / "run"
    duration_s = WINDOWS_PER_ITERATION * RewardConfig.window_s
    assert main(["run", "--engine", "inproc", "--no-progress", "--duration", str(duration_s), "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(f"{out}: online velocity ") and ", 1 iteration, " in line and "x real time" in line


ZENOH_SUMMARY = {"module_faults": 0, "module_missed_rewards": {"spine": 0, "front": 0}, "world_dropped_messages": 0,
                 "launcher_dropped_messages": 0, "broadcaster_dropped_messages": 0,
                 "module_dropped_messages": {"spine": 0, "front": 0}, "module_learning_lost": {}}


def test_a_clean_run_ends_with_no_warning(tmp_path):
    assert closing_warnings(ZENOH_SUMMARY, tmp_path, "lockstep") == []
    assert closing_warnings({"module_faults": 0}, tmp_path, "lockstep") == []  # the in-process engine's


def test_dropped_messages_are_warned_of_at_the_end(tmp_path):
    """A module started twice had the world drop over a thousand set-points and the launcher a
    dozen reports, and the run ended 'completed' with only the launcher's first drop, rate-limited,
    scrolled away."""
    summary = {**ZENOH_SUMMARY, "world_dropped_messages": 1263, "launcher_dropped_messages": 12,
               "module_dropped_messages": {"spine": 0, "front": 3}}
    assert closing_warnings(summary, tmp_path, "lockstep") == [
        "1278 malformed or unexpected message(s) were dropped (world 1263, launcher 12, module front 3: a process "
        "started twice, or another sender on the network?), so the run may differ from the one its seed gives; they "
        f"are logged, rate-limited (the launcher's above, the other processes' in {tmp_path / 'logs'})"]


def test_a_learner_that_went_back_is_warned_of_at_the_end(tmp_path):
    summary = {**ZENOH_SUMMARY, "module_learning_lost": {"left": 1, "spine": 2}}
    assert closing_warnings(summary, tmp_path, "lockstep") == [
        "the learner of left (1), spine (2) went back to an earlier iteration: its process started again without its "
        "learning (a module restarted by hand takes --resume to continue from its checkpoint; module_learning_lost "
        "in summary.json)"]


def test_a_duration_that_is_no_whole_number_of_windows_is_noted_at_the_start(tmp_path, capsys):
    """It was cut to the last whole window without a word until the progress bar's total."""
    window_s = RewardConfig.window_s
    duration_s = WINDOWS_PER_ITERATION * window_s + window_s / 2
    assert main(["run", "--engine", "inproc", "--no-progress", "--duration", str(duration_s),
                 "--out", str(tmp_path / "run")]) == 0
    err = capsys.readouterr().err
    assert (f"note: --duration {duration_s:g} s is no whole number of {window_s:g} s windows: the run ends with the "
            f"last whole one, at {WINDOWS_PER_ITERATION * window_s:g} s") in err
    assert main(["run", "--engine", "inproc", "--no-progress", "--duration", str(WINDOWS_PER_ITERATION * window_s),
                 "--out", str(tmp_path / "whole")]) == 0
    assert "note:" not in capsys.readouterr().err


def test_a_failed_run_ends_with_its_warnings_then_its_error(tmp_path, capsys):
    """The warnings came only after a completed run, though a failed one's summary counts its
    dropped messages too."""
    (tmp_path / "summary.json").write_text(json.dumps({**ZENOH_SUMMARY, "world_dropped_messages": 2}))
    stopped_with(tmp_path, "lockstep", "error: the world process exited with code 1")
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("warning: 2 malformed or unexpected message(s) were dropped (world 2: ")
    assert err[1:] == ["error: the world process exited with code 1"]
    stopped_with(tmp_path / "nothing-written", "lockstep", "interrupted")
    assert capsys.readouterr().err == "interrupted\n"


def test_the_duration_note_keeps_every_digit_of_a_long_run():
    """:g wrote --duration 1000001 as 1e+06, and the run's end as 1e+06 too."""
    assert duration_note(RunConfig(duration_s=1000001.0)) == (
        "--duration 1000001 s is no whole number of 2.5 s windows: the run ends with the last whole one, at 1000000 s")
    assert duration_note(RunConfig(duration_s=1000000.0)) is None
