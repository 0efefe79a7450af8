"""The distributed engine: same bits as in-process, neighbour-only traffic, clean shutdown."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import time

import pytest

from bus import keys
from bus.schema import ClockState
from bus.session import free_tcp_port, loopback_endpoint
from bus.trace import TraceWriter
from launch.cli import main
from launch.config import WINDOWS_PER_ITERATION
from reward_broadcaster.core import RewardConfig
from tests.integration.conftest import (PATIENT, dies_with_pytest, launched_by, running,
                                        sigterm_a_thread_other_than_the_main_one, wait_until_gone)
from tests.shared import assert_same_run

WINDOW_S = RewardConfig.window_s


def read_rows(path):
    with open(path) as f:
        return list(csv.reader(f))


def events(out) -> list[dict]:
    return [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]


def assert_valid_run(out):
    """Every output file is complete: CSVs of whole rows (each ends its line, its numbers
    parse, a reward's kind is a kind), JSON loads, and the summary counts the rewards' rows."""
    for name in ("rewards.csv", "theta.csv", "events.jsonl"):
        text = (out / name).read_text()
        assert text == "" or text.endswith("\n"), f"{name} ends inside a row"
    rewards = read_rows(out / "rewards.csv")
    assert rewards[0] == ["window", "t_end_s", "reward_m_s", "kind"]
    for window, t_end_s, reward_m_s, kind in rewards[1:]:
        int(window), float(t_end_s), float(reward_m_s)
        assert kind in ("plus", "minus", "random", "frozen"), kind
    theta = read_rows(out / "theta.csv")
    assert theta and all(len(row) == 12 for row in theta)
    for row in theta[1:]:
        int(row[0]), float(row[1]), [float(p) for p in row[3:]]
    json.loads((out / "config.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["windows"] == len(rewards) - 1
    for line in (out / "events.jsonl").read_text().splitlines():
        json.loads(line)
    return summary


def run_both_engines(roombots, tmp_path, *args: str, zenoh_options: tuple[str, ...] = ()) -> dict:
    """Run ``roombots run ARGS`` in process and over Zenoh (with ``zenoh_options`` too); their
    run files must be identical."""
    runs = {}
    for engine, extra in (("inproc", ()), ("zenoh", (*PATIENT, *zenoh_options))):
        out = tmp_path / engine
        done = roombots.run("run", *args, "--engine", engine, "--out", str(out), "--no-progress", *extra)
        assert done.returncode == 0, done.stderr
        assert "matplotlib" not in done.stderr, "the launcher's lines (and with -v its processes'), no other library's"
        runs[engine] = out
    assert_same_run(runs["inproc"], runs["zenoh"])
    assert json.loads((runs["zenoh"] / "summary.json").read_text())["engine"] == "zenoh"
    assert (runs["zenoh"] / "logs" / "world.log").exists(), "the processes ran"
    return runs


@pytest.mark.slow
def test_zenoh_lockstep_equals_inproc_bit_for_bit(roombots, tmp_path, capsys):
    """Also with a trace, a --name and -v, which change no bit: the trace passes `trace check`
    and `trace summary` counts its messages; --name gives every process the robot's name, the
    prefix of every key; -v gives the processes' debug lines."""
    runs = run_both_engines(roombots, tmp_path, "--robot", "type1", "--duration", "30", "--seed", "7",
                            zenoh_options=("-v", "--trace", "--name", "alpha"))
    windows = int(30 / WINDOW_S)
    assert len(read_rows(runs["zenoh"] / "rewards.csv")) == 1 + windows
    assert len(read_rows(runs["zenoh"] / "theta.csv")) == 1 + (windows // WINDOWS_PER_ITERATION) * 5
    summary = json.loads((runs["zenoh"] / "summary.json").read_text())
    assert summary["module_missed_rewards"] == dict.fromkeys(["front", "hind", "left", "right", "spine"], 0)

    assert "DEBUG module[spine] module_agent: window 1: reward" in (runs["zenoh"] / "logs" / "module-spine.log").read_text()
    trace = str(runs["zenoh"] / "trace.mcap")
    assert main(["trace", "check", trace]) == 0, capsys.readouterr().out
    capsys.readouterr()
    assert main(["trace", "summary", trace]) == 0
    table = capsys.readouterr().out
    ticks = windows * WINDOW_S / 0.02
    counts = {row.split()[0]: row.split()[1] for row in table.splitlines()[2:] if not row.startswith("-")}
    assert counts[keys.clock_link_key("alpha", "spine", "front")] == f"{ticks:.0f}"
    assert counts[keys.tick_key("alpha")] == f"{ticks + 1:.0f}"  # the last one announces the end
    assert counts[keys.control_key("alpha")] == "1"  # the launcher's stop
    assert counts[keys.reward_key("alpha")] == f"{windows}"
    assert keys.clock_link_key("alpha", "front", "hind") not in table
    assert all(key.startswith("roombots/alpha/") for key in counts if key != "total")


def test_both_engines_agree_with_a_failure_a_freeze_a_terrain_and_settings_of_their_own(roombots, tmp_path):
    """Every setting that reaches the processes through world.json or the served settings
    (two failures at one tick, named out of order: both engines record them in one order)."""
    runs = run_both_engines(roombots, tmp_path, "--duration", "15", "--seed", "3", "--fail", "right@5",
                            "--fail", "left@5", "--freeze-on-fail", "--terrain", "0.05", "--physics", "friction=0.8",
                            "--cpg", "frequency_hz=0.9", "--settle", "0.5", "--spsa-a", "0.05")
    events = [json.loads(line) for line in (runs["zenoh"] / "events.jsonl").read_text().splitlines()]
    assert [e["module"] for e in events if e["event"] == "module_failed"] == ["left", "right"]
    # Each setting reached the runs: agreeing on the defaults would prove nothing.
    assert [row[3] for row in read_rows(runs["zenoh"] / "rewards.csv")[1:]] == ["plus", "minus"] + ["frozen"] * 4
    run = json.loads((runs["zenoh"] / "config.json").read_text())["run"]
    assert (run["spsa"]["gain_a"], run["reward"]["settle_s"], run["cpg"]["frequency_hz"]) == (0.05, 0.5, 0.9)
    assert (run["world"]["physics"]["friction"], run["world"]["terrain"]["amplitude_m"]) == (0.8, 0.05)


def test_a_last_odd_window_has_theta_rows_of_its_own(roombots, tmp_path):
    """Three windows: iteration 1, then a lone window whose random draw is the best so far
    (seed 0) and must not be written under iteration 1 again."""
    runs = run_both_engines(roombots, tmp_path, "--learner", "random", "--duration", str(3 * WINDOW_S), "--seed", "0")
    rows = [(int(r[0]), float(r[1]), r[2], r[3:]) for r in read_rows(runs["zenoh"] / "theta.csv")[1:]]
    assert sorted({(i, t) for i, t, _, _ in rows}) == [(1, 2 * WINDOW_S), (2, 3 * WINDOW_S)]
    assert len({(i, m) for i, _, m, _ in rows}) == len(rows)
    rewards = [float(r[2]) for r in read_rows(runs["zenoh"] / "rewards.csv")[1:]]
    assert rewards[2] > max(rewards[:2])  # so the last rows carry a θ not written before
    last = {m: theta for i, _, m, theta in rows if i == 2}
    assert all(last[m] != theta for i, _, m, theta in rows if i == 1)


def test_both_engines_record_a_fall_at_the_same_tick(roombots, tmp_path):
    """Random search turns Type 2 over at 17.08 s with seed 49, the earliest fall of seeds 0–59."""
    runs = run_both_engines(roombots, tmp_path, "--robot", "type2", "--learner", "random", "--duration", "20",
                            "--seed", "49")
    names = [e["event"] for e in events(runs["zenoh"])]
    assert "turned_over" in names
    assert json.loads((runs["zenoh"] / "summary.json").read_text())["times_turned_over"] == names.count("turned_over")


def fail_alike_in_both_engines(roombots, tmp_path, *args: str, zenoh_options: tuple[str, ...],
                               env: dict | None = None) -> dict[str, str]:
    """Run ``roombots run ARGS`` in process and over Zenoh (with ``zenoh_options`` too): both
    must fail with exit code 1 and the same last line, lock no module (no warning, no
    module_faults) and leave identical run files. Returns each engine's stderr."""
    stderrs, last_lines = {}, {}
    for engine, extra in (("inproc", ()), ("zenoh", zenoh_options)):
        out = tmp_path / engine
        run = roombots.start("run", *args, "--engine", engine, "--out", str(out), "--no-progress", *extra, env=env)
        _, stderrs[engine] = run.communicate(timeout=180)
        assert run.returncode == 1 and "warning" not in stderrs[engine], stderrs[engine]
        last_lines[engine] = stderrs[engine].strip().splitlines()[-1].replace(str(out), "DIR")
        summary = json.loads((out / "summary.json").read_text())
        assert summary["status"] == "failed" and summary["module_faults"] == 0
    assert last_lines["zenoh"] == last_lines["inproc"]
    assert_same_run(tmp_path / "zenoh", tmp_path / "inproc")
    return stderrs


def test_oscillators_that_diverge_end_the_run_alike_in_both_engines(roombots, tmp_path):
    """γ far too stiff for the control period: in the zenoh engine each module process exited
    with it, the world locked each as lost (a warning of five faults), and the error named
    another module at a later tick, the world having ticked on without the first. The world's
    step deadline is shorter than the launcher's wait for other modules' halts (front halts at
    tick 2, the others do not): it must not lock the module that halted meanwhile."""
    stderrs = fail_alike_in_both_engines(roombots, tmp_path, "--duration", "5", "--cpg", "gamma=140", "--learner",
                                         "random", zenoh_options=("--step-deadline", "0.8"))
    last_line = stderrs["inproc"].strip().splitlines()[-1]
    assert last_line.startswith("error: module front's oscillators diverged (NaN/Inf) at tick 2"), last_line


def test_trace_check_fails_on_a_clock_message_between_non_neighbours(roombots, tmp_path):
    path = tmp_path / "bad.mcap"
    graph = {"spine": ["front", "hind"], "front": ["spine"], "hind": ["spine"]}
    with TraceWriter(path, "robot", graph) as trace:
        for sender, receiver in (("spine", "front"), ("front", "spine"), ("spine", "hind"), ("hind", "spine"),
                                 ("front", "hind")):
            trace.record(keys.clock_link_key("robot", sender, receiver), 1,
                         ClockState(sender, receiver, 0, 1.0, 0.0).encode())
    check = roombots.run("trace", "check", str(path))
    assert check.returncode == 1
    assert check.stdout.splitlines() == ["clock message from front to hind, which are not neighbours (1 messages)",
                                         f"{path}: 1 problem(s)"]


def wait_for_rewards(out, at_least, timeout_s=120):
    """Wait until the run's rewards.csv holds at least ``at_least`` rewards (rows after its header)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (out / "rewards.csv").exists() and len(read_rows(out / "rewards.csv")) - 1 >= at_least:
            return
        time.sleep(0.2)
    raise AssertionError("the run produced no rewards")


def test_sigterm_stops_every_process_and_leaves_valid_files(roombots, tmp_path):
    out = tmp_path / "term"
    launcher = roombots.start("run", "--engine", "zenoh", "--duration", "2000", "--out", str(out), "--no-progress")
    wait_for_rewards(out, 3)
    assert len(launched_by(launcher.pid)) == 7
    launcher.send_signal(signal.SIGTERM)
    while launcher.poll() is None:  # and again and again, as an impatient user would: the clean-up still ends
        time.sleep(0.05)
        launcher.send_signal(signal.SIGTERM)
    launcher.communicate(timeout=10)
    # 130, as a single stop gives; or the default action of a SIGTERM this loop sent after the
    # launcher had put its handlers back on its way out, its clean-up done (the files below).
    assert launcher.returncode in (130, -signal.SIGTERM)
    assert wait_until_gone(launcher.pid) == []
    summary = assert_valid_run(out)
    assert summary["status"] == "interrupted"
    assert summary["windows"] >= 3
    assert "launcher_dropped_messages" in summary, "written at the very end of the zenoh engine's clean-up"
    assert (out / "learning.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # drawn for what ran


@pytest.mark.parametrize("options, n_children", [([], 7), (["--secure"], 8)])  # --secure: and the router
def test_children_exit_on_their_own_when_the_launcher_is_killed(roombots, tmp_path, options, n_children):
    out = tmp_path / "kill"
    launcher = roombots.start("run", "--engine", "zenoh", "--duration", "2000", "--out", str(out), "--no-progress",
                              *options)
    wait_for_rewards(out, 2)
    children = launched_by(launcher.pid)
    assert len(children) == n_children
    launcher.send_signal(signal.SIGKILL)
    launcher.wait()
    assert wait_until_gone(launcher.pid) == []


A_TEST_RUNNER = """
import sys, time
from tests.integration.conftest import Roombots
launcher = Roombots().start("run", "--engine", "zenoh", "--duration", "2000", "--out", sys.argv[1], "--no-progress")
print(launcher.pid, flush=True)
time.sleep(600)
"""


def test_a_launcher_a_test_started_stops_with_its_children_when_pytest_is_killed(tmp_path):
    """A CI timeout's SIGKILL runs no fixture's teardown: what the tests started must stop anyway."""
    import subprocess
    import sys

    runner = subprocess.Popen([sys.executable, "-c", A_TEST_RUNNER, str(tmp_path / "run")], stdout=subprocess.PIPE,
                              text=True, preexec_fn=dies_with_pytest)
    launcher_pid = None
    try:
        launcher_pid = int(runner.stdout.readline())
        try:
            wait_for_rewards(tmp_path / "run", 1)
            assert len(launched_by(launcher_pid)) == 7
        finally:
            runner.kill()
            runner.wait()
        assert wait_until_gone(launcher_pid) == []
        deadline = time.monotonic() + 60
        while running(launcher_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not running(launcher_pid), "the launcher outlived the test runner"
    finally:  # what this test is about failed: a 2000 s run must not go on eating the suite's CPUs
        runner.kill()
        if launcher_pid is not None:  # its pid only while it runs: once gone, the number may be another's
            for pid in ([launcher_pid] if running(launcher_pid) else []) + launched_by(launcher_pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


def test_the_router_stops_on_a_sigterm_that_lands_in_one_of_zenohs_threads(roombots):
    """The kernel hands a process's SIGTERM (the launcher's stop, or its parent-death signal) to
    any of its threads; the router must stop whichever one gets it, not only its main thread."""
    endpoint = loopback_endpoint(free_tcp_port())
    router = roombots.start("router", "--listen", endpoint)
    assert f"up, listening on {endpoint};" in router.stderr.readline(), "it says where to connect"
    sigterm_a_thread_other_than_the_main_one(router.pid)  # one of Zenoh's
    router.communicate(timeout=10)
    assert router.returncode == 0


def test_realtime_run_keeps_to_the_wall_clock_and_walks(roombots, tmp_path):
    out = tmp_path / "realtime"
    # A deadline of 5 s: no module kept off a loaded machine's CPUs is locked, while a world that
    # stopped reading its set-points would still lock them all within the 10 s.
    done = roombots.run("run", "--engine", "zenoh", "--sync", "realtime", "--duration", "10", "--out", str(out),
                        "--no-progress", "--step-deadline", "5")
    assert done.returncode == 0, done.stderr
    summary = assert_valid_run(out)
    assert summary["windows"] == int(10 / WINDOW_S)
    # From tick 0 on: never ahead of the wall clock (in lockstep it runs some 5 times faster). A
    # tick's own length is not asserted: after a stall on a loaded machine the world catches up in
    # short ticks.
    assert summary["realtime_factor"] < 1.001
    assert summary["startup_s"] > 0  # the processes' start, not in the factor
    assert summary["best_velocity_cm_s"] > 0.5
    assert summary["module_faults"] == 0, "no module hung: none may be locked as unresponsive"
    assert any(float(value) != 0.5 for row in read_rows(out / "theta.csv")[1:] for value in row[3:]), \
        "the modules learnt: θ left its start"
    zenoh_options = json.loads((out / "config.json").read_text())["zenoh"]
    assert zenoh_options["sync"] == "realtime" and zenoh_options["step_deadline_s"] == 5.0
    assert f"listen=['tcp/127.0.0.1:{zenoh_options['port']}']" in (out / "logs" / "world.log").read_text(), \
        "config.json records the free port the world was given"


def test_a_first_stop_signal_during_the_clean_up_cannot_cut_it_short(tmp_path, capsys, monkeypatch):
    """A Ctrl-C or SIGTERM may first come while a finished run stops its processes: the run
    stays completed, with its trace finished and every count in its summary."""
    import os

    from launch import distributed
    from tests.in_process_cli import roombots_here

    stop = distributed.Children.stop
    signalled = []

    def stop_with_a_signal(children):
        os.kill(os.getpid(), signal.SIGTERM)
        signalled.append(True)
        stop(children)

    monkeypatch.setattr(distributed.Children, "stop", stop_with_a_signal)
    out = tmp_path / "run"
    code, err = roombots_here(capsys, "run", "--duration", "5", "--trace", "--out", str(out), "--no-progress")
    assert code == 0 and signalled == [True], err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and "launcher_dropped_messages" in summary
    assert (out / "trace.mcap").read_bytes().endswith(b"\x89MCAP0\r\n"), "the trace's footer is written"


def test_a_first_stop_signal_while_a_complete_runs_processes_end_on_their_own_is_ignored(tmp_path, capsys,
                                                                                          monkeypatch):
    """After the last tick the launcher gives its children time to end on their own; a signal
    then would have marked a complete run interrupted (and a sweep would run it again)."""
    import os
    import subprocess

    from launch import distributed
    from tests.in_process_cli import roombots_here

    supervise, wait = distributed.supervise, subprocess.Popen.wait
    signalled = []

    def supervise_then_flag(*args, **kwargs):
        unfinished = supervise(*args, **kwargs)
        signalled.append(False)
        return unfinished

    def wait_with_a_signal(process, timeout=None):
        if signalled == [False]:  # the first wait for a child once the run is over
            signalled[0] = True
            os.kill(os.getpid(), signal.SIGTERM)
        return wait(process, timeout)

    monkeypatch.setattr(distributed, "supervise", supervise_then_flag)
    monkeypatch.setattr(subprocess.Popen, "wait", wait_with_a_signal)
    out = tmp_path / "run"
    code, err = roombots_here(capsys, "run", "--duration", "5", "--out", str(out), "--no-progress")
    assert signalled == [True]
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
