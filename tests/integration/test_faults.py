"""A module that dies, hangs or restarts, a broadcaster that restarts or dies, a world that
dies, a process stopped while it connects: the run goes on (or stops cleanly) and nothing
measured is lost."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bus import keys
from bus.trace import check, scan
from launch.config import WINDOWS_PER_ITERATION
from launch.distributed import LATE_REPORT_S
from reward_broadcaster.core import RewardConfig
from tests.integration.conftest import PATIENT, dies_with_pytest, launched_by, wait_until_gone
from tests.integration.test_zenoh_engine import (
    assert_valid_run,
    events,
    read_rows,
    wait_for_rewards,
)


def process_of(launcher_pid: int, needle: str) -> int:
    """PID of the launched process whose command line contains ``needle``."""
    for pid in launched_by(launcher_pid):
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        if needle in cmdline:
            return pid
    raise AssertionError(f"no process with {needle!r}")


def thetas(out: Path, module: str) -> list[list[float]]:
    with open(out / "theta.csv") as f:
        return [[float(v) for v in row[3:]] for row in csv.reader(f) if row[2] == module]


def start(roombots, out: Path, duration: str, *extra: str):
    return roombots.start("run", "--engine", "zenoh", "--duration", duration, "--out", str(out), "--no-progress",
                          "--trace", *extra)


def stop_and_check(launcher, out: Path) -> None:
    """Stop a run with SIGTERM: every process must be gone and the run's files whole."""
    launcher.send_signal(signal.SIGTERM)
    # The world, then the others, get 3 s each before they are killed, and learning.png is drawn
    # after: on a machine loaded with a second test run that took longer than 10 s.
    launcher.communicate(timeout=30)
    assert launcher.returncode == 130, "README: a run stopped by a signal exits with code 130"
    assert wait_until_gone(launcher.pid) == []
    assert_valid_run(out)


def test_a_killed_module_is_locked_and_the_others_keep_learning(roombots, tmp_path):
    out = tmp_path / "killed"
    launcher = start(roombots, out, "30", *PATIENT)  # the killed module's fault alone
    wait_for_rewards(out, 4)
    os.kill(process_of(launcher.pid, "--module left"), signal.SIGKILL)
    _, err = launcher.communicate(timeout=180)
    assert launcher.returncode == 0, err
    summary = assert_valid_run(out)
    assert summary["windows"] == int(30 / RewardConfig.window_s)
    lost = [e for e in events(out) if e["event"] == "module_lost"]
    assert [e["module"] for e in lost] == ["left"]
    assert lost[0]["locked_at"] == "current" and len(lost[0]["angles_rad"]) == 3, "render locks it there"
    assert summary["module_faults"] == 1
    assert "warning: 1 time(s) a module process died or hung and its joints were locked" in err
    spine = thetas(out, "spine")
    after = [row for row, (_, t) in zip(spine, [(r[0], float(r[1])) for r in read_rows(out / "theta.csv")[1:]
                                                   if r[2] == "spine"]) if t > lost[0]["t_s"] + 4]
    assert len({tuple(row) for row in after}) > 1, "the living modules' θ must keep changing"
    assert check(out / "trace.mcap") == []
    assert wait_until_gone(launcher.pid) == []


def test_a_run_stopped_soon_after_a_module_died_keeps_every_theta_row(roombots, tmp_path):
    """The iterations after a module died wait LATE_REPORT_S for its report before their rows
    are written; a run stopped before that must still write them."""
    out = tmp_path / "stopped"
    launcher = start(roombots, out, "2000")
    wait_for_rewards(out, 4)
    os.kill(process_of(launcher.pid, "--module left"), signal.SIGKILL)
    wait_for_event(out, "module_lost", "left")
    wait_for_rewards(out, len(read_rows(out / "rewards.csv")) - 1 + 3 * WINDOWS_PER_ITERATION)
    written_before_the_stop = sum(row[2] == "spine" for row in read_rows(out / "theta.csv")[1:])
    stop_and_check(launcher, out)
    # The last iteration's reports may still have been on their way when the launcher stopped.
    reported = (len(read_rows(out / "rewards.csv")) - 1) // WINDOWS_PER_ITERATION - 1
    spine = [int(row[0]) for row in read_rows(out / "theta.csv")[1:] if row[2] == "spine"]
    assert spine[:reported] == list(range(1, reported + 1))
    if len(spine) == written_before_the_stop:
        pytest.skip(f"the iterations after the loss took over {LATE_REPORT_S:g} s of wall time here, so their rows "
                    "were written on time-out before the stop, whose path this test is for")


def wait_for_event(out: Path, event: str, module: str, timeout_s: float = 120) -> float:
    """Sim time (s) of the first ``event`` of ``module`` in the run's events.jsonl, once it is there."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = [e["t_s"] for e in events(out) if e["event"] == event and e.get("module") == module]
        if found:
            return found[0]
        time.sleep(0.2)
    raise AssertionError(f"no {event} of {module} within {timeout_s} s")


def test_a_restarted_module_resumes_from_its_checkpoint(roombots, tmp_path):
    """How much sim time the restart takes depends on the machine's speed, so the run is
    stopped once the module has been back for three iterations."""
    out = tmp_path / "resumed"
    launcher = start(roombots, out, "2000", "--restart-failed")
    wait_for_rewards(out, 12)
    checkpoint = json.loads((out / "checkpoints" / "hind.json").read_text())
    os.kill(process_of(launcher.pid, "--module hind"), signal.SIGKILL)
    rejoined_s = wait_for_event(out, "module_rejoined", "hind")
    wait_for_rewards(out, int(rejoined_s / RewardConfig.window_s) + 3 * WINDOWS_PER_ITERATION)
    stop_and_check(launcher, out)
    names = [e["event"] for e in events(out) if e.get("module") == "hind" or e.get("process") == "module-hind"]
    assert {"module_lost", "process_restarted"} <= set(names[:names.index("module_rejoined")])
    times = [e["t_s"] for e in events(out)]
    assert times == sorted(times), "events.jsonl is in robot time order, the launcher's own events too"
    log = (out / "logs" / "module-hind.log").read_text()
    assert "resumed from" in log
    assert checkpoint["learner"]["iteration"] >= 2
    # Started afresh, its update count would fall back to 0; resumed, it goes on from there.
    iterations = [report["iteration"] for _, report in sorted(status_reports(out / "trace.mcap")["hind"].items())]
    assert iterations == sorted(iterations) and iterations[-1] > checkpoint["learner"]["iteration"]
    # Its first report after the restart reaches the launcher too: from the first iteration that
    # ends after it rejoined, every iteration but the last (stopped midway) has its row.
    rows = [(int(r[0]), float(r[1]), r[2]) for r in read_rows(out / "theta.csv")[1:]]
    since = sorted({i for i, t, _ in rows if t > rejoined_s})[:-1]
    assert since and {i for i, _, m in rows if m == "hind"} >= set(since)


@pytest.mark.parametrize("sync, rewards_before", [("lockstep", 4), ("realtime", 1)])
def test_a_hung_module_is_locked_and_rejoins_when_continued(roombots, tmp_path, sync, rewards_before):
    """Lockstep: the world waits the step deadline for the module's set-points. Realtime waits
    for nobody: it tells a hung module by a tick left unanswered for the step deadline, and
    applies the others' set-points meanwhile."""
    out = tmp_path / "hung"
    # A deadline of 4 s: a healthy neighbour, which waits half as long for the hung module's clock
    # in lockstep, keeps 2 s to spare on a loaded machine.
    launcher = start(roombots, out, "2000", "--sync", sync, "--step-deadline", "4")
    wait_for_rewards(out, rewards_before)
    pid = process_of(launcher.pid, "--module front")
    os.kill(pid, signal.SIGSTOP)
    unresponsive_s = wait_for_event(out, "module_unresponsive", "front")
    os.kill(pid, signal.SIGCONT)
    assert wait_for_event(out, "module_rejoined", "front") > unresponsive_s
    assert {e["module"] for e in events(out) if e["event"] == "module_unresponsive"} == {"front"}
    stop_and_check(launcher, out)


@pytest.mark.parametrize("sync, duration, why", [
    ("lockstep", "30", "so the run differs from the one its seed gives"),
    ("realtime", "12", "(realtime waits half a control period for a reward;"),
])
def test_rewards_that_came_too_late_for_their_update_are_counted_and_warned_of(roombots, tmp_path, sync, duration,
                                                                                why):
    """A broadcaster stopped for longer than the modules' reward wait: each module skips those
    updates, so a lockstep run is no longer the one its seed gives, and must say so."""
    out = tmp_path / "late"
    launcher = start(roombots, out, duration, "--sync", sync)
    wait_for_rewards(out, 1)
    pid = process_of(launcher.pid, "reward_broadcaster")
    os.kill(pid, signal.SIGSTOP)
    modules = ["front", "hind", "left", "right", "spine"]
    deadline = time.monotonic() + 60
    while not all("gave up waiting for the reward of window" in (out / "logs" / f"module-{m}.log").read_text()
                  for m in modules):
        assert time.monotonic() < deadline, "the modules must give up on a reward while the broadcaster is stopped"
        time.sleep(0.2)
    os.kill(pid, signal.SIGCONT)
    _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 0, err
    summary = assert_valid_run(out)
    missed = summary["module_missed_rewards"]
    assert sorted(missed) == modules and min(missed.values()) >= 1, missed
    assert "a window's reward came too late for front (" in err and why in err


def test_a_robot_whose_every_module_hung_takes_them_back(roombots, tmp_path):
    """With no module left to wait for, the lockstep world still reads its inbox, so the hung
    module's set-points bring it back (and a stop would still be heard)."""
    out = tmp_path / "alone"
    launcher = start(roombots, out, "2000", "--robot", "chain:1")
    wait_for_rewards(out, 4)
    pid = process_of(launcher.pid, "--module m0")
    os.kill(pid, signal.SIGSTOP)
    unresponsive_s = wait_for_event(out, "module_unresponsive", "m0")
    os.kill(pid, signal.SIGCONT)
    # Its set-points for the tick it failed at may arrive just after the deadline, on a busy machine.
    assert wait_for_event(out, "module_rejoined", "m0", timeout_s=30) >= unresponsive_s
    stop_and_check(launcher, out)


def reward_windows(out: Path) -> list[int]:
    return [int(row[0]) for row in read_rows(out / "rewards.csv")[1:]]


def windows_after_the_gap(windows: list[int]) -> list[int] | None:
    """The windows recorded after the first missing one, or None while none is missing."""
    for i in range(1, len(windows)):
        if windows[i] != windows[i - 1] + 1:
            return windows[i:]
    return None


def status_reports(trace: Path) -> dict[str, dict[int, dict]]:
    """module -> window -> the status report it sent at the window's start, from the trace."""
    reports: dict[str, dict[int, dict]] = {}

    def visit(key: str, _log_time_ns: int, data: dict) -> None:
        if keys.parse_key(key).kind == "status" and not data["final"]:
            reports.setdefault(data["module"], {})[data["window"]] = data

    scan(trace, visit)
    return reports


def test_the_broadcaster_can_die_and_come_back(roombots, tmp_path):
    """Windows without a reward are skipped and keep θ; rewards and learning resume, and the
    modules' SPSA pairs stay in step. How many windows the outage costs depends on the
    machine's speed, so the run is stopped once three iterations have been rewarded after it."""
    out = tmp_path / "reward"
    launcher = start(roombots, out, "2000", "--restart-failed")
    wait_for_rewards(out, 4)
    os.kill(process_of(launcher.pid, "reward_broadcaster"), signal.SIGKILL)
    deadline = time.monotonic() + 120
    while len(windows_after_the_gap(reward_windows(out)) or []) < 3 * WINDOWS_PER_ITERATION + 1:
        assert time.monotonic() < deadline, "the rewards did not come back"
        time.sleep(0.2)
    stop_and_check(launcher, out)
    assert any(e["event"] == "process_restarted" and e["process"] == "reward" for e in events(out))
    recorded = reward_windows(out)
    after = windows_after_the_gap(recorded)
    assert after == list(range(after[0], after[0] + len(after))), "only the outage may lose rewards"
    # A reward on its way when the broadcaster was killed, or the first one of the new
    # broadcaster before a module has seen it come up, may reach the launcher and not a module.
    # The new broadcaster publishes only once the launcher has answered it, so every reward a
    # module learnt from is recorded.
    edges = {recorded[len(recorded) - len(after) - 1], after[0]}
    rewarded_pairs = {w for w in recorded if w % WINDOWS_PER_ITERATION == 0 and w + 1 in recorded}
    reports = status_reports(out / "trace.mcap")
    assert sorted(reports) == ["front", "hind", "left", "right", "spine"]
    for module, at in reports.items():
        assert all(r["kind"] == ("plus" if w % 2 == 0 else "minus") for w, r in at.items()), (module, "out of step")
        # The pair of windows w, w + 1 was learnt from if the module's update count rose by window
        # w + 2. Pairs that end after the last recorded window are not judged: the modules may
        # get rewards that the launcher, stopping, no longer records.
        pairs = [w for w in sorted(at) if w % WINDOWS_PER_ITERATION == 0 and w + WINDOWS_PER_ITERATION in at
                 and w + 1 <= recorded[-1]]
        learnt = {w for w in pairs if at[w + WINDOWS_PER_ITERATION]["iteration"] > at[w]["iteration"]}
        assert learnt <= rewarded_pairs, (module, "learnt from a reward never recorded", sorted(learnt - rewarded_pairs))
        missed = {w for w in pairs if w in rewarded_pairs} - learnt
        assert all({w, w + 1} & edges for w in missed), (module, "ignored rewards", sorted(missed))
        assert set(pairs) - learnt, (module, "the outage must cost an update")
        rows = {int(row[0]): row[3:] for row in read_rows(out / "theta.csv")[1:] if row[2] == module}
        for iteration in sorted(rows):
            pair = (iteration - 1) * WINDOWS_PER_ITERATION
            if iteration - 1 in rows and pair in pairs:
                changed = rows[iteration] != rows[iteration - 1]
                assert changed == (pair in learnt), (module, iteration, "θ changed" if changed else "θ kept")


@pytest.mark.parametrize("process, sig, error", [
    ("world_sim", signal.SIGKILL, "the world process exited with code -9"),
    # Without --restart-failed: no window would be measured any more.
    ("reward_broadcaster", signal.SIGKILL, "the reward broadcaster exited with code -9"),
    # Someone else's SIGTERM: the broadcaster stops cleanly, but the run has not ended.
    ("reward_broadcaster", signal.SIGTERM, "the reward broadcaster exited with code 130"),
    # Stopped (or hung) for good: the run waited for ever, or ended 'completed' with almost no window measured.
    ("world_sim", signal.SIGSTOP, "the world process exited with code -9"),
    ("reward_broadcaster", signal.SIGSTOP, "the reward broadcaster exited with code -9"),
])
def test_a_dead_world_or_broadcaster_stops_the_run_with_an_error_and_keeps_the_results(roombots, tmp_path,
                                                                                      process, sig, error):
    out = tmp_path / "dead"
    launcher = start(roombots, out, "2000")
    wait_for_rewards(out, 3)
    os.kill(process_of(launcher.pid, process), sig)
    _, err = launcher.communicate(timeout=60)
    assert launcher.returncode == 1
    assert error in err and "results up to then are kept" in err
    if sig == signal.SIGSTOP:
        assert f"{error.split(' exited')[0]} stopped answering (its liveliness token went while it runs" in err
    summary = assert_valid_run(out)
    assert (out / "learning.png").is_file()
    assert summary["launcher_dropped_messages"] == 0  # counted also when the run fails
    assert summary["status"] == "failed" and summary["windows"] >= 3
    assert wait_until_gone(launcher.pid) == []


def test_a_process_stopped_while_its_session_is_still_opening_exits_cleanly(tmp_path):
    """A module whose world is not up yet retries its connection; SIGTERM then is a stop, not a crash."""
    from bus.session import free_tcp_port, loopback_endpoint

    module = subprocess.Popen([sys.executable, "-m", "module_agent", "--robot", "robot", "--module", "spine",
                               "--connect", loopback_endpoint(free_tcp_port()), "--mode", "client", "--no-scouting", "-v"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=dies_with_pytest)
    try:
        for line in module.stdout:
            if "cannot open the Zenoh session yet" in line:
                break
        module.send_signal(signal.SIGTERM)
        output, _ = module.communicate(timeout=10)
    finally:
        module.kill()
        module.wait()
    assert module.returncode == 130, output  # stopped by a signal, not at its run's end
    assert "Traceback" not in output and "stopping on SIGTERM" in output
