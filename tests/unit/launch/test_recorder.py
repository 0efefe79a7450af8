"""RunRecorder: summary.json's timing (the real-time factor counts from tick 0, start-up apart) and its files."""

import errno
import itertools
import json
import os
import time

import numpy as np
import pytest

from launch.recorder import (FALL_SPILL_S, REWARD_COLUMNS, THETA_COLUMNS, OutDirBusy, RunRecorder, run_in_progress,
                             windows_with_posture_change)
from world_sim.world import tick_timing


NOW_S = 1000.0
"""The wall clock the recorder reads while a test runs: fixed, so that no stall moves its figures."""


@pytest.fixture(autouse=True)
def stopped_clock(monkeypatch):
    monkeypatch.setattr(time, "perf_counter", lambda: NOW_S)


def recorder_with_rewards(tmp_path, robot_s: float, wall_s: float) -> RunRecorder:
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    for window in range(int(robot_s / 2.5)):
        recorder.reward(window, 2.5 * (window + 1), 0.1, "plus")
    recorder.started = NOW_S - wall_s  # as if the run had started wall_s ago
    return recorder


def test_tick_timing_reports_the_wall_time_of_all_ticks():
    timing = tick_timing(np.array([0.001, 0.002, 0.003, 0.010]))
    assert timing["ticking_wall_s"] == pytest.approx(0.016)
    assert timing["tick_p50_ms"] == pytest.approx(2.5)
    assert tick_timing(np.zeros(0)) == {}


def test_the_realtime_factor_counts_from_tick_0_and_start_up_and_shutdown_are_reported_apart(tmp_path, monkeypatch):
    recorder = recorder_with_rewards(tmp_path, robot_s=100.0, wall_s=12.0)
    monkeypatch.setattr(time, "perf_counter", lambda: NOW_S - 1.5)  # the ticks ended 1.5 s ago
    recorder.ticks_timed(tick_timing(np.full(5000, 0.002)))  # 5000 ticks in 10 s
    monkeypatch.setattr(time, "perf_counter", lambda: NOW_S)
    summary = recorder.close()
    assert summary["realtime_factor"] == pytest.approx(100.0 / 10.0)
    assert summary["startup_s"] == pytest.approx(0.5) and summary["shutdown_s"] == pytest.approx(1.5)
    assert summary["wall_time_s"] == pytest.approx(12.0)
    assert json.loads((tmp_path / "summary.json").read_text())["realtime_factor"] == summary["realtime_factor"]


def test_the_progress_displays_real_time_factor_leaves_start_up_out(tmp_path, monkeypatch):
    """As summary.json's does: 20 s of start-up before a robot that runs 5x real time would
    show as 2.5x after 50 s of robot time. Before a second reward there is nothing to measure."""
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    assert recorder.live_realtime_factor is None
    for window in range(20):
        monkeypatch.setattr(time, "perf_counter", lambda: NOW_S + 20.0 + 0.5 * (window + 1))
        recorder.reward(window, 2.5 * (window + 1), 0.1, "plus")
        if window == 0:
            assert recorder.live_realtime_factor is None, "it would count the start-up"
        else:
            assert recorder.live_realtime_factor == pytest.approx(5.0), window


def test_the_robot_time_heard_until_is_the_latest_reward_or_event(tmp_path):
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    recorder.reward(0, 2.5, 0.1, "plus")
    recorder.event(3.14, "module_lost", module="left")
    assert recorder.heard_until_s == 3.14
    recorder.reward(1, 5.0, 0.1, "minus")
    assert recorder.heard_until_s == 5.0
    recorder.event(7.0, "module_lost", module="left")
    recorder.event(6.0, "module_unresponsive", module="hind")  # recorded late, of an earlier time
    assert recorder.heard_until_s == 7.0, "what was heard until does not roll back"


def test_an_events_time_is_written_without_the_float_noise_of_tick_times_control_period(tmp_path):
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    recorder.event(1087 * 0.02, "module_lost", module="left")  # 21.740000000000002
    recorder.close(status="completed", engine="inproc")
    assert json.loads((tmp_path / "events.jsonl").read_text())["t_s"] == 21.74


def test_a_run_stopped_before_its_timing_counts_from_the_start(tmp_path):
    recorder = recorder_with_rewards(tmp_path, robot_s=100.0, wall_s=20.0)
    summary = recorder.close(status="interrupted")
    assert summary["realtime_factor"] == pytest.approx(100.0 / 20.0)
    assert "startup_s" not in summary


def test_config_json_records_the_versions_that_decide_the_bits(tmp_path):
    RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    versions = json.loads((tmp_path / "config.json").read_text())["versions"]
    assert {"mujoco", "numpy", "numba", "python"} <= set(versions)
    assert versions["numba"] != "not installed"


def test_the_summary_counts_the_falls_and_module_faults_also_of_the_run_a_branch_continues(tmp_path):
    first = RunRecorder(tmp_path / "a", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    first.event(1.0, "turned_over", up_z=-0.6)
    first.event(2.0, "righted", up_z=0.6)
    first.event(3.0, "turned_over", up_z=-0.7)
    first.event(3.5, "module_lost", module="hind")
    summary = first.close()
    assert summary["times_turned_over"] == 2 and summary["module_faults"] == 1
    branch = RunRecorder(tmp_path / "b", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    branch.restore_files({name: (tmp_path / "a" / name).read_text()
                          for name in ("rewards.csv", "theta.csv", "events.jsonl")})
    branch.event(4.0, "module_failed", module="spine")
    branch.event(5.0, "module_unresponsive", module="left")
    summary = branch.close()
    assert summary["times_turned_over"] == 2 and summary["module_faults"] == 2


def test_the_best_upright_window_leaves_out_windows_that_score_a_fall(tmp_path):
    first = RunRecorder(tmp_path / "a", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    for window, reward in enumerate((0.10, 0.30, 0.12, 0.25)):  # windows end at 2.5, 5, 7.5, 10 s
        first.reward(window, 2.5 * (window + 1), reward, "random")
    first.event(4.0, "turned_over", up_z=-0.95)  # in window 1
    first.event(10.0 + FALL_SPILL_S, "righted", up_z=0.95)  # recorded just after window 3
    summary = first.close()
    assert summary["best_velocity_cm_s"] == pytest.approx(30.0)
    assert summary["best_upright_velocity_cm_s"] == pytest.approx(12.0)
    branch = RunRecorder(tmp_path / "b", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    branch.restore_files({name: (tmp_path / "a" / name).read_text()
                          for name in ("rewards.csv", "theta.csv", "events.jsonl")})
    branch.reward(4, 12.5, 0.2, "random")
    assert branch.close()["best_upright_velocity_cm_s"] == pytest.approx(12.0)  # window 4 holds the righting


def test_the_online_velocity_is_the_mean_of_the_last_100_whole_iterations(tmp_path):
    """261 windows are 130 iterations and a lone window, which is no iteration and not counted:
    the mean is over iterations 30-129 (the paper's online velocity: 100 iterations, 400 to
    500), 50 of 0.1 m/s and 50 of 0.3 m/s, none of the first 30's 0.9. One window alone is none."""
    recorder = RunRecorder(tmp_path / "a", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    for window in range(261):
        iteration = window // 2
        reward = 0.5 if window == 260 else 0.9 if iteration < 30 else 0.1 if iteration < 80 else 0.3
        recorder.reward(window, 2.5 * (window + 1), reward, "plus")
    summary = recorder.close()
    assert summary["iterations"] == 130 and summary["online_velocity_cm_s"] == pytest.approx(20.0)
    lone = RunRecorder(tmp_path / "b", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    lone.reward(0, 2.5, 0.1, "plus")
    assert lone.close()["online_velocity_cm_s"] is None


@pytest.mark.parametrize("changes_s", list(itertools.permutations([1.0, 9.0, 14.0])))
def test_the_windows_that_score_a_fall_do_not_depend_on_the_order_the_falls_came_in(changes_s):
    """Falls are scored from the times the recorder was given, which need not be in time
    order (events of several processes, a branch's restored ones): each window (measured
    2.5 s, ending every 2.5 s) scores the falls in its measured part or within FALL_SPILL_S
    after it, whatever the order of the list."""
    t_end_s = [2.5, 5.0, 7.5, 10.0, 12.5, 15.0]
    expected = [True, False, False, True, False, True]  # 1.0 in window 0, 9.0 in 3, 14.0 in 5
    assert windows_with_posture_change(t_end_s, 2.5, list(changes_s)).tolist() == expected


def test_an_iteration_with_a_window_missing_is_no_iteration_and_pairs_no_others(tmp_path):
    """A restarted broadcaster loses the window it was measuring (here window 3): iteration 1
    is broken, and windows 4 and 5 still make iteration 2, not 2 with 4 nor 5 with 6."""
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    for window, reward in [(0, 0.1), (1, 0.1), (2, 0.9), (4, 0.3), (5, 0.3), (6, 0.7)]:
        recorder.reward(window, 2.5 * (window + 1), reward, "plus" if window % 2 == 0 else "minus")
    summary = recorder.close()
    assert summary["iterations"] == 2 and summary["online_velocity_cm_s"] == pytest.approx(20.0)
    assert summary["windows"] == 6 and summary["best_velocity_cm_s"] == pytest.approx(90.0)


def test_a_run_without_upright_windows_has_no_best_upright_velocity(tmp_path):
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    recorder.reward(0, 2.5, 0.3, "plus")
    recorder.event(2.0, "turned_over", up_z=-0.95)
    assert recorder.close()["best_upright_velocity_cm_s"] is None


def test_the_headers_are_on_disk_before_the_first_row(tmp_path):
    """A run that stops (or is saved) before its first reward or estimate leaves valid CSVs."""
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)  # open, not closed
    assert (tmp_path / "rewards.csv").read_text() == ",".join(REWARD_COLUMNS) + "\n"
    assert (tmp_path / "theta.csv").read_text() == ",".join(THETA_COLUMNS) + "\n"
    recorder.close(status="completed")


def test_a_write_cut_off_by_a_full_disk_leaves_whole_rows_only(tmp_path, monkeypatch):
    """Half of an iteration's theta rows reach the disk, then it is full: they are cut off again,
    and once there is room the next iteration's rows follow the last whole ones."""
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    thetas = {module: np.full(9, 0.5) for module in ("front", "hind", "spine")}
    recorder.theta(1, 5.0, thetas)
    whole = (tmp_path / "theta.csv").read_text()
    real_write, calls = os.write, []

    def filling_write(fd, data):
        calls.append(len(data))
        if len(calls) == 1:
            return real_write(fd, data[:len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", filling_write)
    with pytest.raises(OSError) as full:
        recorder.theta(2, 10.0, thetas)
    assert full.value.errno == errno.ENOSPC and full.value.filename == str(tmp_path / "theta.csv"), "it names the file"
    assert len(calls) == 2 and (tmp_path / "theta.csv").read_text() == whole
    monkeypatch.setattr(os, "write", real_write)
    recorder.theta(3, 15.0, thetas)
    recorder.close()
    rows = (tmp_path / "theta.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows[1:]] == ["1"] * 3 + ["3"] * 3


def test_a_restore_cut_off_by_a_full_disk_leaves_the_files_header(tmp_path, monkeypatch):
    """A branch's restore of the rows it continues: the file was emptied first, and a full disk
    then left it without even its header."""
    recorder = RunRecorder(tmp_path / "b", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    real_write = os.write

    def full_but_for_small_writes(fd, data):
        if len(data) > 100:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    rows = "".join(f"{w},{2.5 * (w + 1)!r},0.1,plus\n" for w in range(20))
    monkeypatch.setattr(os, "write", full_but_for_small_writes)
    with pytest.raises(OSError):
        recorder.restore_files({"rewards.csv": ",".join(REWARD_COLUMNS) + "\n" + rows, "theta.csv": "",
                                "events.jsonl": ""})
    monkeypatch.setattr(os, "write", real_write)
    assert (tmp_path / "b" / "rewards.csv").read_text() == ",".join(REWARD_COLUMNS) + "\n"
    recorder.close()


def test_a_second_recorder_in_a_directory_being_written_is_refused_and_touches_nothing(tmp_path):
    out = tmp_path / "run"
    first = RunRecorder(out, {"run": {"seed": 1}}, windows_per_iteration=2, measured_s=2.5)
    first.reward(0, 2.5, 0.1, "plus")
    assert run_in_progress(out)
    with pytest.raises(OutDirBusy, match=f"another run is writing {out}"):
        RunRecorder(out, {"run": {"seed": 2}}, windows_per_iteration=2, measured_s=2.5)
    assert json.loads((out / "config.json").read_text())["run"] == {"seed": 1}
    assert (out / "rewards.csv").read_text().splitlines()[1:] == ["0,2.5,0.1,plus"]
    first.close()
    assert not run_in_progress(out)
    RunRecorder(out, {"run": {"seed": 2}}, windows_per_iteration=2, measured_s=2.5).close()


def test_a_summary_that_cannot_be_made_still_releases_the_directory(tmp_path, monkeypatch):
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    monkeypatch.setattr(recorder, "summary", lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        recorder.close()
    assert not run_in_progress(tmp_path)


def test_a_stop_signal_while_a_row_is_written_waits_until_it_is_counted(tmp_path, monkeypatch):
    """A Ctrl-C between the row's write and the recorder's count of it would leave a summary
    that disagrees with rewards.csv; it is raised once both are done."""
    import signal

    from launch import recorder as recorder_module
    from launch.cli import stopped_by_the_first_signal

    run = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    write = recorder_module.LineFile.append

    def write_then_signal(self, text):
        write(self, text)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(recorder_module.LineFile, "append", write_then_signal)
    with stopped_by_the_first_signal(), pytest.raises(KeyboardInterrupt):
        run.reward(0, 2.5, 0.1, "plus")
    summary = run.close(status="interrupted")
    assert summary["windows"] == 1 and (tmp_path / "rewards.csv").read_text().count("\n") == 2


def test_a_stop_signal_between_two_parts_of_a_partial_write_tears_no_theta_row(tmp_path, monkeypatch):
    """os.write may write part of an iteration's rows; a stop before the rest is written would
    leave a torn row at the end of theta.csv."""
    import signal

    from launch.cli import stopped_by_the_first_signal

    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    real_write, calls = os.write, []

    def half_then_a_signal(fd, data):
        calls.append(len(data))
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)
            return real_write(fd, data[:len(data) // 2])
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", half_then_a_signal)
    with stopped_by_the_first_signal(), pytest.raises(KeyboardInterrupt):
        recorder.theta(1, 5.0, {module: np.full(9, 0.5) for module in ("front", "hind", "spine")})
    monkeypatch.setattr(os, "write", real_write)
    recorder.close(status="interrupted")
    rows = (tmp_path / "theta.csv").read_text().splitlines()
    assert len(calls) == 2 and [row.split(",")[2] for row in rows[1:]] == ["front", "hind", "spine"]


def test_a_run_started_in_a_folder_of_an_earlier_one_removes_what_only_a_run_s_end_writes(tmp_path):
    """A sweep runs a damaged or interrupted trial again in its folder: killed before its end,
    the new run left the old run's summary.json ("completed") beside its own few rows."""
    for name in ("summary.json", "state.pkl", "learning.png"):
        (tmp_path / name).write_text("of the earlier run")
    recorder = RunRecorder(tmp_path, {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == [
        "config.json", "events.jsonl", "rewards.csv", "theta.csv"]
    recorder.close()


def test_a_stop_while_a_branch_restores_its_rows_comes_once_they_are_all_in(tmp_path, monkeypatch):
    """A stop between two of the files (or before the counts) gave a summary of 0 windows
    beside a rewards.csv that held the continued run's rows."""
    import signal

    from launch import recorder as recorder_module

    first = RunRecorder(tmp_path / "a", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    for window in range(4):
        first.reward(window, 2.5 * (window + 1), 0.1, "plus")
    first.close()
    files = {name: (tmp_path / "a" / name).read_text() for name in ("rewards.csv", "theta.csv", "events.jsonl")}
    branch = RunRecorder(tmp_path / "b", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    replace = recorder_module.LineFile.replace

    def stopped_after_the_first_file(self, text):
        replace(self, text)
        if self.path.name == "rewards.csv":
            os.kill(os.getpid(), signal.SIGTERM)

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    monkeypatch.setattr(recorder_module.LineFile, "replace", stopped_after_the_first_file)
    before = signal.signal(signal.SIGTERM, interrupt)
    try:
        with pytest.raises(KeyboardInterrupt):
            branch.restore_files(files)
    finally:
        signal.signal(signal.SIGTERM, before)
    assert branch.close(status="interrupted")["windows"] == 4
