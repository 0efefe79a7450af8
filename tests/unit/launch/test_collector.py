"""The Zenoh engine's launcher: it ends a run only when the last window's reward is recorded,
and it writes θ rows in iteration order whatever order the modules' reports arrive in."""

import json

from bus.schema import Event, Halt, Reward, Status
from launch.config import WINDOWS_PER_ITERATION, Morphosis, RunConfig
from launch.distributed import FINAL_REPORT_WAIT_S, HALT_GRACE_S, LATE_REPORT_S, UNREPORTED, Collector
from launch.recorder import RunRecorder
from tests.shared import FakeClock
from world_sim.morphology import load_morphology

THETA = (0.5,) * 9
TYPE1 = load_morphology("type1")


def collector_for(tmp_path, config, clock=None):
    recorder = RunRecorder(tmp_path, config.to_dict(), WINDOWS_PER_ITERATION, config.reward.measured_s)
    return Collector(config, TYPE1, recorder, progress=None, clock=clock or FakeClock())


def report(module: str, iteration: int) -> Status:
    """A module's status at the start of the window that follows ``iteration``, its θ tagged."""
    window = iteration * WINDOWS_PER_ITERATION
    return Status(module, window, "plus", iteration, (iteration / 100,) * 9, THETA, False, 0)


def theta_rows(tmp_path) -> list[tuple[int, str]]:
    lines = (tmp_path / "theta.csv").read_text().splitlines()[1:]
    return [(int(line.split(",")[0]), line.split(",")[2]) for line in lines]


def test_the_run_is_not_over_before_the_last_reward_is_in(tmp_path):
    config = RunConfig(robot="type1", duration_s=10.0)  # 4 windows of 2.5 s
    collector = collector_for(tmp_path, config)
    modules = TYPE1.module_ids
    for window in range(config.n_windows):
        for module in modules:
            collector.on_status(Status(module, window, "plus" if window % 2 == 0 else "minus",
                                       window // WINDOWS_PER_ITERATION,
                                       THETA, THETA, False, 0))
    for window in range(config.n_windows - 1):
        collector.on_reward(Reward(window, config.reward.window_s * (window + 1), 0.1, window))
    collector.on_event(Event(10.0, "timing", json.dumps({"ticking_wall_s": 1.0})))
    for module in modules:  # sent once the modules had the last reward, which the launcher has not yet
        collector.on_status(Status(module, config.n_windows, "plus", config.n_windows // WINDOWS_PER_ITERATION,
                                   THETA, THETA, True, 0))
    assert not collector.done(set(modules))
    collector.on_reward(Reward(config.n_windows - 1, 10.0, 0.1, 7))
    assert collector.done(set(modules))
    assert len(collector.recorder.rewards) == config.n_windows
    collector.close()
    assert collector.recorder.extra_summary["broadcaster_dropped_messages"] == 7, "the latest reward's count"


def test_a_run_that_ends_before_the_final_reports_still_counts_each_modules_dropped_messages_and_missed_rewards(
        tmp_path):
    """A run stopped or failed mid-way, or a module process that died, sends no final report:
    each module's latest status carries its counts so far."""
    config = RunConfig(robot="type1", duration_s=10.0)
    collector = collector_for(tmp_path, config)
    for window, count in ((0, 1), (1, 3)):
        for module in TYPE1.module_ids:
            n = count if module == "front" else 0
            collector.on_status(Status(module, window, "plus", 0, THETA, THETA, False, n, n))
    collector.on_status(Status("spine", 2, "plus", 1, THETA, THETA, False, 5, 2))
    collector.close()
    assert collector.recorder.extra_summary["module_dropped_messages"] == {
        "front": 3, "hind": 0, "left": 0, "right": 0, "spine": 5}
    assert collector.recorder.extra_summary["module_missed_rewards"] == {
        "front": 3, "hind": 0, "left": 0, "right": 0, "spine": 2}


def test_a_window_no_module_reported_holds_up_no_later_reward_and_none_is_lost(tmp_path):
    """Every module dead or hung through windows 1 and 3 (a one-module robot, say): their
    rewards still come, and are written with their neighbours', not kept back for ever."""
    config = RunConfig(robot="type1", duration_s=10.0)  # 4 windows of 2.5 s
    collector = collector_for(tmp_path, config)
    for window in (0, 2):
        collector.on_status(Status("spine", window, "plus", window // WINDOWS_PER_ITERATION, THETA, THETA, False, 0))
    for window in range(config.n_windows):
        collector.on_reward(Reward(window, config.reward.window_s * (window + 1), 0.1, 0))
    assert collector.recorder.kinds == ["plus", UNREPORTED, "plus"]
    collector.close()
    assert collector.recorder.kinds == ["plus", UNREPORTED, "plus", UNREPORTED]
    rows = [line.split(",") for line in (tmp_path / "rewards.csv").read_text().splitlines()[1:]]
    assert [(int(row[0]), row[3]) for row in rows] == [(0, "plus"), (1, UNREPORTED), (2, "plus"), (3, UNREPORTED)]


def test_a_module_silent_at_the_end_is_given_up_on_after_the_final_wait(tmp_path):
    clock = FakeClock()
    config = RunConfig(robot="type1", duration_s=10.0)
    collector = collector_for(tmp_path, config, clock)
    collector.on_event(Event(10.0, "timing", json.dumps({"ticking_wall_s": 1.0})))
    clock.now_s = 0.9 * FINAL_REPORT_WAIT_S
    assert not collector.done({"spine"})
    clock.now_s = 1.1 * FINAL_REPORT_WAIT_S
    assert collector.done({"spine"})
    assert collector.unfinished({"spine"}) == {"spine"}, "named, and not waited for to end on its own"
    collector.on_status(Status("spine", config.n_windows, "plus", 2, THETA, THETA, True, 0))
    assert collector.unfinished({"spine"}) == set()


def test_a_module_whose_reports_lag_two_iterations_still_gets_its_rows_in_order(tmp_path):
    config = RunConfig(robot="type1", duration_s=50.0)
    collector = collector_for(tmp_path, config)
    late = "spine"
    for iteration in range(1, 5):
        for module in TYPE1.module_ids:
            if module != late:
                collector.on_status(report(module, iteration))
        if iteration >= 3:
            collector.on_status(report(late, iteration - 2))
    for iteration in (3, 4):
        collector.on_status(report(late, iteration))
    expected = [(i, m) for i in range(1, 5) for m in sorted(TYPE1.module_ids)]
    assert theta_rows(tmp_path) == expected


def test_an_attached_module_is_waited_for_from_its_iteration_on_even_before_its_event(tmp_path):
    config = RunConfig(robot="type1", duration_s=50.0,
                       morphosis=(Morphosis("attach", "extra", 10.0, "spine.a.left"), Morphosis("detach", "left", 20.0)))
    collector = collector_for(tmp_path, config)
    for iteration in range(1, 5):
        present = [m for m in (*TYPE1.module_ids, "extra") if (m != "extra" or iteration >= 2)
                   and (m != "left" or iteration < 4)]
        for module in sorted(present, key=lambda m: m == "extra"):  # the new module last
            collector.on_status(report(module, iteration))
    collector.on_status(report("left", 4))  # a detached module's straggler is not the robot's
    rows = theta_rows(tmp_path)
    assert [m for i, m in rows if i == 2] == sorted([*TYPE1.module_ids, "extra"])
    assert [m for i, m in rows if i == 4] == sorted([*set(TYPE1.module_ids) - {"left"}, "extra"])
    assert rows == sorted(rows)


def test_a_report_that_overtakes_an_earlier_one_of_its_module_changes_no_order(tmp_path):
    config = RunConfig(robot="type1", duration_s=50.0)
    collector = collector_for(tmp_path, config)
    for iteration in (1, 2):
        for module in TYPE1.module_ids:
            if (module, iteration) != ("front", 1):
                collector.on_status(report(module, iteration))
    assert theta_rows(tmp_path) == []  # iteration 2 is complete, but waits for iteration 1
    collector.on_status(report("front", 1))
    assert theta_rows(tmp_path) == [(i, m) for i in (1, 2) for m in sorted(TYPE1.module_ids)]


def test_a_dead_modules_iterations_are_written_after_waiting_and_at_the_end(tmp_path):
    clock = FakeClock()
    config = RunConfig(robot="type1", duration_s=50.0)
    collector = collector_for(tmp_path, config, clock)
    alive = [m for m in TYPE1.module_ids if m != "left"]
    for iteration, at_s in ((1, 0.0), (2, 0.9 * LATE_REPORT_S)):
        clock.now_s = at_s
        for module in alive:
            collector.on_status(report(module, iteration))
    collector.flush_estimates()
    assert theta_rows(tmp_path) == []
    clock.now_s = 1.05 * LATE_REPORT_S
    collector.flush_estimates()
    assert [i for i, _ in theta_rows(tmp_path)] == [1] * 4
    collector.close()
    assert [i for i, _ in theta_rows(tmp_path)] == [1] * 4 + [2] * 4


def test_a_report_after_its_module_was_given_up_on_holds_up_no_later_iteration(tmp_path):
    clock = FakeClock()
    config = RunConfig(robot="type1", duration_s=50.0)
    collector = collector_for(tmp_path, config, clock)
    for module in TYPE1.module_ids:
        if module != "left":
            collector.on_status(report(module, 1))
    clock.now_s = 1.05 * LATE_REPORT_S
    collector.flush_estimates()  # iteration 1 without left, which hung through it
    collector.on_status(report("left", 1))  # it speaks again
    for module in TYPE1.module_ids:
        collector.on_status(report(module, 2))
    rows = theta_rows(tmp_path)
    assert rows == ([(1, m) for m in sorted(set(TYPE1.module_ids) - {"left"})] + [(1, "left")]
                    + [(2, m) for m in sorted(TYPE1.module_ids)])


def test_the_collector_keeps_which_modules_are_detached(tmp_path):
    config = RunConfig(robot="type1", duration_s=20.0, morphosis=(Morphosis("detach", "left", 5.0),
                                                                   Morphosis("attach", "left", 7.5, "spine.b.left")))
    collector = collector_for(tmp_path, config)
    collector.on_event(Event(5.0, "module_detached", json.dumps({"module": "left", "tick": 250})))
    assert collector.detached == {"left"}
    collector.on_event(Event(7.5, "module_attached", json.dumps({"module": "left", "tick": 375})))
    assert collector.detached == set() and collector.attached == ["left"]


def test_a_module_detached_before_the_end_is_not_waited_for(tmp_path):
    """Its process, hung (or slow to leave), still runs at the end: it sends no final report,
    and the run waited FINAL_REPORT_WAIT_S for one, then warned of it as hung."""
    config = RunConfig(robot="type1", duration_s=10.0, morphosis=(Morphosis("detach", "left", 5.0),))
    collector = collector_for(tmp_path, config)
    collector.on_event(Event(5.0, "module_detached", json.dumps({"module": "left", "tick": 250})))
    for window in range(config.n_windows):
        collector.on_reward(Reward(window, config.reward.window_s * (window + 1), 0.1, 0))
    collector.on_event(Event(10.0, "timing", json.dumps({"ticking_wall_s": 1.0})))
    staying = set(TYPE1.module_ids) - {"left"}
    for module in staying:
        collector.on_status(Status(module, config.n_windows, "plus", 2, THETA, THETA, True, 0))
    assert collector.unfinished(set(TYPE1.module_ids)) == set()
    assert collector.done(set(TYPE1.module_ids))
    collector.detached.clear()  # as if its module_detached event had been lost: the robot at the end still decides
    assert collector.unfinished(set(TYPE1.module_ids)) == set()


def test_events_it_cannot_record_or_act_on_are_refused_and_change_nothing(tmp_path):
    """A world of someone else's making (README "Real modules"), or a stranger, may send any
    well-formed event; the launcher drops what it cannot record instead of crashing."""
    import pytest

    from bus.schema import MessageError

    config = RunConfig(robot="type1", duration_s=30.0, morphosis=(Morphosis("attach", "extra", 10.0, "spine.a.left"),))
    collector = collector_for(tmp_path, config)
    bad = [Event(5.0, "module_failed", json.dumps({"module": "left", "t_s": 5})),
           Event(5.0, "turned_over", json.dumps({"event": "x"})),
           Event(5.0, "module_attached", json.dumps({})),
           Event(5.0, "module_attached", json.dumps({"module": "stranger"})),
           Event(5.0, "module_attached", json.dumps({"module": ["extra"]})),  # unhashable
           Event(5.0, "module_detached", json.dumps({"module": {"extra": 1}})),
           Event(5.0, "module_lost", json.dumps({})),  # learning.png names the module of every module event
           Event(5.0, "module_unresponsive", json.dumps({"module": "stranger"})),
           Event(5.0, "module_detached", json.dumps({"module": "left"})),
           Event(5.0, "timing", json.dumps({"duration_s": 1e9})),
           Event(5.0, "timing", json.dumps({"ticking_wall_s": "fast"})),
           Event(5.0, "timing", json.dumps({"ticking_wall_s": 10 ** 400}))]
    for event in bad:
        with pytest.raises(MessageError):
            collector.on_event(event)
    assert collector.attached == [] and collector.detached == set() and collector.finished_at is None
    assert collector.recorder.extra_summary == {} and (tmp_path / "events.jsonl").read_text() == ""
    collector.on_event(Event(10.0, "module_attached", json.dumps({"module": "extra", "parent": "spine.a.left"})))
    assert collector.attached == ["extra"]
    collector.on_event(Event(11.0, "oddity", json.dumps({"self": 1})))  # recorder.event's own argument's name
    assert json.loads((tmp_path / "events.jsonl").read_text().splitlines()[-1]) == {"t_s": 11.0, "event": "oddity",
                                                                                  "self": 1}


def test_the_worlds_timing_event_is_one_the_launcher_takes():
    import numpy as np

    from launch.distributed import TIMING_FIELDS
    from world_sim.world import tick_timing

    assert set(tick_timing(np.ones(3))) | {"world_dropped_messages"} == set(TIMING_FIELDS)


def test_a_status_for_a_window_the_run_does_not_have_is_refused(tmp_path):
    import pytest

    from bus.schema import MessageError

    config = RunConfig(robot="type1", duration_s=10.0)  # 4 windows
    collector = collector_for(tmp_path, config)
    with pytest.raises(MessageError, match="window 4; the run has 4"):
        collector.on_status(Status("front", 4, "plus", 2, THETA, THETA, False, 0))
    collector.on_reward(Reward(0, 2.5, 0.1, 0))
    assert collector.recorder.rewards == [], "no window's kind was taken from it"


def test_a_status_on_another_modules_key_is_dropped(tmp_path):
    """Under --secure the router lets a module publish on its own status key only; the key,
    not the payload, says whose report it is."""
    from bus import keys
    from bus.runtime import Inbox
    from launch.distributed import _dispatch

    config = RunConfig(robot="type1", duration_s=10.0)
    collector = collector_for(tmp_path, config)
    inbox = Inbox()
    forged = Status("front", 0, "plus", 0, (0.99,) * 9, THETA, False, 0)
    _dispatch(collector, inbox, keys.status_key("robot", "spine"), forged.encode())
    assert inbox.dropped == 1 and collector.kinds == {} and collector.estimates == {}
    _dispatch(collector, inbox, keys.status_key("robot", "front"), forged.encode())
    assert inbox.dropped == 1 and collector.kinds == {0: "plus"}


def test_a_stop_signal_as_a_reward_is_taken_from_the_reports_cannot_lose_it(tmp_path, monkeypatch):
    """The reward leaves the collector's queue and reaches rewards.csv together: a Ctrl-C in
    between is raised once it is written (the clean-up writes only what is still queued)."""
    import os
    import signal

    import pytest

    from launch.cli import stopped_by_the_first_signal

    config = RunConfig(robot="type1", duration_s=10.0)
    collector = collector_for(tmp_path, config)
    record = collector.recorder.reward

    def signal_then_record(*args):
        os.kill(os.getpid(), signal.SIGINT)  # after the pop, before the write
        record(*args)

    monkeypatch.setattr(collector.recorder, "reward", signal_then_record)
    for module in TYPE1.module_ids:
        collector.on_status(Status(module, 0, "plus", 0, THETA, THETA, False, 0))
    with stopped_by_the_first_signal(), pytest.raises(KeyboardInterrupt):
        collector.on_reward(Reward(0, 2.5, 0.1, 0))
    collector.close()
    assert (tmp_path / "rewards.csv").read_text().splitlines()[1:] == ["0,2.5,0.1,plus"]


def test_a_stop_signal_as_an_iterations_estimates_are_taken_from_the_reports_cannot_lose_them(tmp_path,
                                                                                              monkeypatch):
    """The θ rows of an iteration leave the collector's reports and reach theta.csv together."""
    import os
    import signal

    import pytest

    from launch.cli import stopped_by_the_first_signal

    collector = collector_for(tmp_path, RunConfig(robot="type1", duration_s=10.0))
    record = collector.recorder.theta

    def signal_then_record(*args):
        os.kill(os.getpid(), signal.SIGINT)  # after the pop, before the write
        record(*args)

    monkeypatch.setattr(collector.recorder, "theta", signal_then_record)
    with stopped_by_the_first_signal(), pytest.raises(KeyboardInterrupt):
        for module in TYPE1.module_ids:
            collector.on_status(report(module, 1))
    collector.close()
    assert theta_rows(tmp_path) == [(1, module) for module in sorted(TYPE1.module_ids)]


def test_a_reward_of_no_window_of_the_run_or_again_is_refused(tmp_path):
    """rewards.csv holds each window once, in order (iterations are read from its pairs)."""
    import pytest

    from bus.schema import MessageError

    config = RunConfig(robot="type1", duration_s=10.0)  # 4 windows
    collector = collector_for(tmp_path, config)
    collector.on_reward(Reward(1, 5.0, 0.1, 0))
    for bad, problem in ((Reward(4, 12.5, 0.1, 0), "the run has 4"), (Reward(1, 5.0, 0.2, 0), "after that of window 1"),
                         (Reward(0, 2.5, 0.1, 0), "after that of window 1")):
        with pytest.raises(MessageError, match=problem):
            collector.on_reward(bad)
    assert [r.window for r in collector.rewards] == [1]


def test_a_report_that_cannot_be_written_at_the_clean_up_costs_not_the_rest(tmp_path):
    """A full disk as the queued reports are written: the collector still closes (θ rows
    waiting, dropped counts) before the error goes on."""
    import pytest

    from bus import keys
    from bus.runtime import Inbox
    from launch.distributed import _clean_up

    config = RunConfig(robot="type1", duration_s=10.0)
    collector = collector_for(tmp_path, config)
    closed = []
    collector.close = lambda: closed.append(True)

    def disk_full(*args):
        raise OSError(28, "No space left on device")

    collector.on_reward = disk_full
    inbox = Inbox()
    inbox._queue.put((keys.reward_key("robot"), Reward(0, 2.5, 0.1, 0).encode()))
    children = type("NoChildren", (), {"stop": lambda self: None})()
    with pytest.raises(OSError, match="No space left"):
        _clean_up("robot", children, None, None, inbox, collector, collector.recorder)
    assert closed == [True] and collector.recorder.extra_summary["launcher_dropped_messages"] == 0


def test_a_second_report_of_a_window_is_taken_once_and_one_unlike_the_first_is_refused(tmp_path):
    """Two processes running one module (a hung one restarted by hand, or one id started on two
    hosts) wrote two different θ rows of one iteration without a word."""
    import pytest

    from bus.schema import MessageError

    config = RunConfig(robot="type1", duration_s=20.0)
    collector = collector_for(tmp_path, config)
    collector.on_status(report("spine", 1))
    collector.on_status(report("spine", 1))  # a copy: nothing more
    other = Status("spine", WINDOWS_PER_ITERATION, "plus", 1, (0.3,) * 9, THETA, False, 0)
    with pytest.raises(MessageError, match="a second report of spine's window 2, unlike the first: do two processes "
                                           r"run spine\? \(start each module once\)"):
        collector.on_status(other)
    for module in ("front", "hind", "left", "right"):
        collector.on_status(report(module, 1))
    assert sorted(theta_rows(tmp_path)) == [(1, m) for m in ("front", "hind", "left", "right", "spine")]
    spine = next(line for line in (tmp_path / "theta.csv").read_text().splitlines() if ",spine," in line)
    assert float(spine.split(",")[3]) == report("spine", 1).theta[0], "the first report's θ"



def test_a_restarted_module_may_report_a_window_its_former_process_reported_otherwise(tmp_path):
    """Resumed from its checkpoint, it missed a reward its former process had learnt from: the
    launcher took its report for a second process's, and counted it as dropped."""
    import pytest

    from bus.schema import MessageError

    collector = collector_for(tmp_path, RunConfig(robot="type1", duration_s=20.0))
    collector.on_status(report("spine", 1))
    collector.restarted("spine")
    resumed = Status("spine", WINDOWS_PER_ITERATION, "plus", 1, (0.3,) * 9, THETA, False, 0)
    collector.on_status(resumed)
    for module in ("front", "hind", "left", "right"):
        collector.on_status(report(module, 1))
    spine = next(line for line in (tmp_path / "theta.csv").read_text().splitlines() if ",spine," in line)
    assert float(spine.split(",")[3]) == report("spine", 1).theta[0], "the first report's θ"
    with pytest.raises(MessageError, match="a second report of spine's window 3, unlike the first"):
        for theta in (0.4, 0.5):  # a later window, reported twice otherwise, is two processes again
            collector.on_status(Status("spine", WINDOWS_PER_ITERATION + 1, "minus", 1, (theta,) * 9, THETA, False, 0))


def test_a_module_whose_learner_goes_back_to_an_earlier_iteration_is_counted_and_warned_of(tmp_path, caplog):
    """A module restarted by hand with the printed command, which has no --resume, starts at
    θ = 0.5 again: the run went on and ended 'completed' with no word of the learning lost.
    A module detached and plugged in again is a fresh one, and starts afresh rightly."""
    config = RunConfig(robot="type1", duration_s=40.0, morphosis=(Morphosis("detach", "left", 15.0),
                                                                   Morphosis("attach", "left", 20.0, "spine.b.left")))
    collector = collector_for(tmp_path, config)
    for iteration in (1, 2):
        collector.on_status(report("spine", iteration))
        collector.on_status(report("left", iteration))
    collector.on_status(Status("spine", 3 * WINDOWS_PER_ITERATION, "plus", 0, THETA, THETA, False, 0))
    collector.on_status(Status("spine", 3 * WINDOWS_PER_ITERATION + 1, "minus", 0, THETA, THETA, False, 0))
    collector.on_status(Status("spine", 2 * WINDOWS_PER_ITERATION + 1, "minus", 2, THETA, THETA, False, 0))  # overtaken
    collector.on_event(Event(15.0, "module_detached", json.dumps({"module": "left", "tick": 750})))
    collector.on_status(Status("left", 4 * WINDOWS_PER_ITERATION, "plus", 0, THETA, THETA, False, 0))
    # Random search counts every window. Killed in window 3 and resumed from its checkpoint at
    # window 2 (iteration 2), hind runs window 3 only in part, unrewarded: it reports iteration
    # 2 at window 4, less than its former process at window 3, but no less than at window 2.
    for window, iteration in ((2, 2), (3, 3)):
        collector.on_status(Status("hind", window, "random", iteration, THETA, THETA, False, 0))
    collector.restarted("hind")
    collector.on_status(Status("hind", 4, "random", 2, THETA, THETA, False, 0))
    # Restarted afresh in the last iteration, a module reports no window that starts one again:
    # its final report tells.
    assert config.n_windows == 16
    collector.on_status(report("right", 7))  # window 14, the last iteration's first
    collector.restarted("right")
    collector.on_status(Status("right", 15, "minus", 0, THETA, THETA, False, 0))
    collector.on_status(Status("right", config.n_windows, "minus", 0, THETA, THETA, True, 0))
    collector.close()
    assert collector.recorder.extra_summary["module_learning_lost"] == {"right": 1, "spine": 1}, \
        "counted once, then from 0 on"
    assert [r.getMessage() for r in caplog.records if r.levelname == "WARNING"] == [
        f"{module} reports learner iteration 0 after {before}: its process started again without its learning "
        "(restart a module with --resume to continue from its checkpoint)" for module, before in (("spine", 2),
                                                                                                 ("right", 7))]


def test_a_module_restarted_too_late_to_rejoin_the_world_is_not_waited_for(tmp_path):
    """Its new process came up after the world's end and waited for ticks: the launcher waited
    FINAL_REPORT_WAIT_S for a final report that could not come. One that rejoined is waited for."""
    config = RunConfig(robot="type1", duration_s=10.0)  # 4 windows of 2.5 s
    modules = set(TYPE1.module_ids)
    for rejoined in (False, "event", "report"):
        collector = collector_for(tmp_path / str(rejoined), config)
        collector.restarted("left")
        if rejoined == "event":
            collector.on_event(Event(9.0, "module_rejoined", json.dumps({"module": "left"})))
        elif rejoined == "report":  # restarted before tick 0, where the world records no loss, so no rejoining
            collector.on_status(Status("left", 0, "plus", 0, THETA, THETA, False, 0))
        for window in range(config.n_windows):
            collector.on_reward(Reward(window, config.reward.window_s * (window + 1), 0.1, 0))
        collector.on_event(Event(10.0, "timing", json.dumps({"ticking_wall_s": 1.0})))
        for module in modules - {"left"}:
            collector.on_status(Status(module, config.n_windows, "plus", 2, THETA, THETA, True, 0))
        assert collector.done(modules) is not bool(rejoined)
        assert collector.unfinished(modules) == ({"left"} if rejoined else set())


def test_the_launcher_remembers_only_a_modules_latest_reports(tmp_path):
    """A run of MAX_TICKS would otherwise hold some 4 GB of reports."""
    from launch.distributed import REPORTS_REMEMBERED

    config = RunConfig(robot="type1", duration_s=400.0)
    collector = collector_for(tmp_path, config)
    for window in range(3 * REPORTS_REMEMBERED):
        collector.on_status(Status("spine", window, "plus", window // 2, THETA, THETA, False, 0))
    assert len(collector.reported["spine"]) == REPORTS_REMEMBERED


def test_a_window_lost_with_a_restarted_broadcaster_does_not_hold_the_end(tmp_path):
    """Every final report and the last window's reward are in, but window 1's reward never
    came (its broadcaster died in it): no later reward can bring it, so the run is done now,
    not FINAL_REPORT_WAIT_S later."""
    config = RunConfig(robot="type1", duration_s=10.0)  # 4 windows of 2.5 s
    collector = collector_for(tmp_path, config)
    for window in (0, 2, 3):
        collector.on_reward(Reward(window, config.reward.window_s * (window + 1), 0.1, 0))
    collector.on_event(Event(10.0, "timing", json.dumps({"ticking_wall_s": 1.0})))
    for module in TYPE1.module_ids:
        collector.on_status(Status(module, config.n_windows, "plus", 2, THETA, THETA, True, 0))
    assert collector.done(set(TYPE1.module_ids))
    collector.close()
    assert [line.split(",")[0] for line in (tmp_path / "rewards.csv").read_text().splitlines()[1:]] == ["0", "2", "3"]


def test_the_halt_named_is_the_one_the_in_process_engine_stops_at(tmp_path):
    """The earliest tick's, from the module first in the robot's order (the in-process engine
    runs the controllers so, and stops at the first that raises); it waits for the others of
    that tick up to HALT_GRACE_S, since they may arrive in any order."""
    clock = FakeClock()
    collector = collector_for(tmp_path, RunConfig(robot="type1", duration_s=10.0), clock)
    assert collector.halted() is None
    collector.on_halt(Halt("left", 3, "left at 3"))
    collector.on_halt(Halt("right", 2, "right at 2"))
    assert collector.halted() is None, "front, hind and spine may still halt at tick 2"
    collector.on_halt(Halt("hind", 2, "hind at 2"))
    clock.now_s += HALT_GRACE_S
    assert collector.halted() == "hind at 2"
    for module in ("spine", "front"):
        collector.on_halt(Halt(module, 2, f"{module} at 2"))
    assert collector.halted() == "spine at 2", "type1's order: spine, front, hind, left, right"


def test_every_module_halted_ends_the_wait_at_once(tmp_path):
    collector = collector_for(tmp_path, RunConfig(robot="type1", duration_s=10.0))
    for module in reversed(TYPE1.module_ids):
        collector.on_halt(Halt(module, 0, f"{module} at 0"))
    assert collector.halted() == f"{TYPE1.module_ids[0]} at 0"


def test_a_halt_on_another_modules_key_or_of_a_stranger_is_dropped(tmp_path):
    from bus import keys
    from bus.runtime import Inbox
    from launch.distributed import _dispatch

    collector = collector_for(tmp_path, RunConfig(robot="type1", duration_s=10.0))
    inbox = Inbox()
    _dispatch(collector, inbox, keys.halt_key("robot", "spine"), Halt("front", 0, "forged").encode())
    _dispatch(collector, inbox, keys.halt_key("robot", "ghost"), Halt("ghost", 0, "a stranger").encode())
    assert inbox.dropped == 2 and collector.halts == {}
    _dispatch(collector, inbox, keys.halt_key("robot", "front"), Halt("front", 0, "front at 0").encode())
    assert inbox.dropped == 2 and set(collector.halts) == {"front"}
