"""The module process's shell: what it tells the launcher is already in its checkpoint."""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest

from bus import keys
from bus.runtime import Inbox
from bus.schema import MessageError, Neighbours, Status
from module_agent.__main__ import ModuleProcess
from module_agent.controller import ModuleController
from module_agent.cpg import CpgConfig
from module_agent.learners import SpsaConfig, SpsaLearner

TICKS = 5


class CheckpointReadingSender:
    """Stands in for the status sender: notes each report with the checkpoint on disk as it is sent."""

    def __init__(self, checkpoint_path):
        self.checkpoint_path = checkpoint_path
        self.sent: list[tuple[int, int, int | None]] = []

    def put(self, payload: bytes) -> None:
        status = Status.decode(payload)
        on_disk = json.loads(self.checkpoint_path.read_text()) if self.checkpoint_path.exists() else None
        self.sent.append((status.window, status.iteration, on_disk and on_disk["learner"]["iteration"]))


def test_a_window_is_reported_only_once_its_checkpoint_is_written(tmp_path):
    process = a_process_at_its_window_start(tmp_path)
    for tick in range(6 * TICKS):
        new_window = process.controller.starts_window(tick)
        process.controller.on_tick(tick, {}, 0.1 + 0.01 * tick if new_window and tick else None)
        if new_window:
            process._start_window()
    assert [(window, iteration) for window, iteration, _ in process.pub_status.sent] == [
        (0, 0), (1, 0), (2, 1), (3, 1), (4, 2), (5, 2)]
    for window, iteration, checkpointed in process.pub_status.sent:
        assert checkpointed is not None and checkpointed >= iteration, (window, iteration, checkpointed)


def test_in_realtime_a_neighbour_silent_for_a_while_counts_as_unplugged():
    """Its last clock state is used while it is recent, not held on for ever."""
    from module_agent.__main__ import REALTIME_CLOCK_MAX_AGE_TICKS

    process = a_realtime_process_with_clocks({("front", 99): (1.0, 0.0),
                                              ("hind", 99 - REALTIME_CLOCK_MAX_AGE_TICKS): (0.0, 1.0)})
    assert process._neighbour_clocks(100) == {"front": (1.0, 0.0), "hind": (0.0, 1.0)}
    assert process._neighbour_clocks(101) == {"front": (1.0, 0.0)}
    assert process._neighbour_clocks(100 + REALTIME_CLOCK_MAX_AGE_TICKS + 1) == {}


def a_realtime_process_with_clocks(clocks: dict[tuple[str, int], tuple[float, float]]) -> ModuleProcess:
    """A realtime module shell of neighbours front and hind, both live, that has received ``clocks``."""
    process = ModuleProcess.__new__(ModuleProcess)
    process.args, process.live, process.clocks = SimpleNamespace(sync="realtime"), {"front", "hind"}, dict(clocks)
    process.latest_clock = {n: max(((t, state) for (m, t), state in clocks.items() if m == n), default=(-1, None))
                            for n in ("front", "hind")}
    return process


def test_in_realtime_a_tick_of_a_burst_is_coupled_to_its_neighbours_states_before_it_not_after():
    """Run in a burst, tick 100 may find front's states of ticks up to 120 in already: it takes
    the newest before it, 99's, not a state from 0.4 s on."""
    process = a_realtime_process_with_clocks({("front", 98): (0.0, 1.0), ("front", 99): (1.0, 0.0),
                                              ("front", 120): (-1.0, 0.0)})
    assert process._neighbour_clocks(100) == {"front": (1.0, 0.0)}
    assert process._neighbour_clocks(121) == {"front": (-1.0, 0.0)}


def test_a_module_that_missed_ticks_of_a_window_does_not_wait_for_its_reward():
    """It would not learn from it (it resumed after the window's start, or missed its end), so
    waiting would only stall the robot."""
    from argparse import Namespace

    controller = ModuleController("m", [], CpgConfig(), SpsaLearner(np.full(9, 0.5), np.random.default_rng(0),
                                                                    SpsaConfig()), TICKS, 0.02)
    controller.on_tick(TICKS + 2, {}, None)  # joined window 1 after its start, as a resumed module does
    process = ModuleProcess.__new__(ModuleProcess)
    process.controller, process.settings = controller, type("Settings", (), {"ticks_per_window": TICKS})()
    process.args, process.broadcaster_up, process.rewards = Namespace(sync="lockstep", reward_wait=1.5), True, {}
    process.unrewarded = 0
    waited = []
    process._wait_for = lambda ready, what, timeout_s: waited.append(what)
    assert process._reward_for(2 * TICKS) is None and waited == []
    for tick in range(2 * TICKS, 3 * TICKS):  # window 2 it runs whole: its reward is waited for
        controller.on_tick(tick, {}, None)
    assert process._reward_for(3 * TICKS) is None and waited == ["the reward of window 2"]
    for tick in range(3 * TICKS, 4 * TICKS - 1):  # window 3 without its last tick: it is not
        controller.on_tick(tick, {}, None)
    assert process._reward_for(4 * TICKS) is None and waited == ["the reward of window 2"]
    for tick in range(4 * TICKS, 5 * TICKS):  # window 4 whole, then the next window's first tick missed
        controller.on_tick(tick, {}, None)
    assert process._reward_for(5 * TICKS + 1) is None and waited == ["the reward of window 2", "the reward of window 4"]
    process.rewards = {1: 0.1, 5: 0.2, 6: 0.3}  # window 1's never asked for: the module missed its end
    for tick in range(5 * TICKS + 1, 6 * TICKS):
        controller.on_tick(tick, {}, None)
    assert process._reward_for(6 * TICKS) == 0.2 and process.rewards == {6: 0.3}
    assert process.unrewarded == 2, "windows 2 and 4, run whole, had no reward: their updates were skipped"


def run_ticks(process: ModuleProcess, arriving: list[list[int]], step=None) -> list[int]:
    """Run the shell's loop on ticks arriving in batches (each batch pending together, as the
    inbox hands them over), until none is left; the ticks it ran. step: what running one does
    (default: the controller's on_tick, without neighbours)."""
    from bus.schema import Tick

    batches = [[Tick(t, 0.02 * t) for t in batch] for batch in arriving]
    stepped = []

    def pump(timeout_s):
        if not batches:
            process.stopped = True
            return
        process.ticks = batches.pop(0)

    def run_one(tick):
        stepped.append(tick.tick)
        (step or (lambda t: process.controller.on_tick(t.tick, {})))(tick)

    process._pump, process.step, process.ticks = pump, run_one, []
    process.run()
    return stepped


def a_bare_process(sync: str = "lockstep") -> ModuleProcess:
    """The shell's tick loop state around a controller of its own, without a bus."""
    process = ModuleProcess.__new__(ModuleProcess)
    process.controller = ModuleController("m", [], CpgConfig(), SpsaLearner(np.full(9, 0.5), np.random.default_rng(0),
                                                                            SpsaConfig()), TICKS, 0.02)
    process.stopped, process.world_gone, process.run_unconfirmed, process.run_id = False, False, False, "run-a"
    process.args = SimpleNamespace(sync=sync, reward_wait=1.5, deadline=1.0, startup_timeout=60.0)  # the module's defaults
    return process


def test_a_tick_that_comes_again_is_not_run_again():
    """A duplicate (or stale) tick on the way would step the oscillators twice and send the
    neighbours a second, different clock state for the same tick."""
    assert run_ticks(a_bare_process(), [[0], [1], [2], [2], [1], [3]]) == [0, 1, 2, 3]


@pytest.mark.parametrize("sync, run, learnt", [("realtime", [0, 1, 2, 3, 4], True), ("lockstep", [0, 1, 3, 4], False)])
def test_in_realtime_ticks_that_come_together_are_each_run_so_their_window_is_learnt_from(sync, run, learnt):
    """A realtime world catching up after a stall releases its ticks in a burst. Run only the
    newest, the others would count as missed, and no module would learn from the window."""
    process = a_bare_process(sync)
    assert run_ticks(process, [[0], [1], [3, 2, 3], [4]]) == run
    assert process.controller.ran_window_before(TICKS) == learnt


def test_in_realtime_a_backlog_longer_than_a_burst_is_skipped_to_its_newest_tick():
    """This module itself stopped (it hung): it catches up at once, as in lockstep."""
    from module_agent.__main__ import REALTIME_BURST_MAX_TICKS

    backlog = list(range(1, REALTIME_BURST_MAX_TICKS + 2))
    assert run_ticks(a_bare_process("realtime"), [[0], backlog, [backlog[-1] + 1]]) == [0, backlog[-1],
                                                                                       backlog[-1] + 1]


def settings_reply(**changes) -> dict:
    """The world's settings reply as JSON carries it, with some fields changed (None: removed)."""
    from launch.config import RunConfig

    data = json.loads(json.dumps({"controller": RunConfig().controller_settings().to_dict(), "n_ticks": 100}))
    for path, value in changes.items():
        *parents, last = path.split("__")
        target = data
        for key in parents:
            target = target[key]
        if value is None:
            del target[last]
        else:
            target[last] = value
    return data


@pytest.mark.parametrize("changes, problem", [
    ({"controller__spsa": None}, "no 'spsa'"),
    ({"controller__learner": "genetic"}, "learner must be one of spsa, random, frozen, got 'genetic'"),
    ({"controller__ticks_per_window": 0}, "ticks_per_window must be an integer >= 1, got 0"),
    ({"controller__control_period_s": "20 ms"}, "control_period_s must be a finite number, got '20 ms'"),
    ({"controller__freeze_at_window": -1}, "freeze_at_window must be null or an integer >= 0, got -1"),
    ({"controller__cpg__phase_clock_clock_rad": None}, None),  # a field a newer world may leave out: its default
    ({"controller__cpg__phase_clock_clock_rad": "π"}, "phase_clock_clock_rad must be a finite number, got 'π'"),
    ({"controller__cpg__extra": 1}, "unexpected keyword argument 'extra'"),
])
def test_settings_a_module_cannot_use_end_it_as_unusable_naming_the_field(changes, problem):
    """A world of another version, or not this project's, may send anything: the module ends
    with exit code 2 and a line that says what it could not use, not with a traceback."""
    from bus.runtime import Unusable, reading
    from module_agent.settings import ControllerSettings

    data = settings_reply(**changes)
    if problem is None:
        with reading("the world's settings"):
            ControllerSettings.from_dict(data["controller"])
        return
    with pytest.raises(Unusable, match="^the world's settings cannot be used by this version: .*" + re.escape(problem)):
        with reading("the world's settings"):
            ControllerSettings.from_dict(data["controller"])


@pytest.mark.parametrize("plugged, problem", [
    (Neighbours("hind", {"a.end": "spine"}), "it names the neighbours of hind, not of front"),
    (Neighbours("front", {"a.end": "front"}), "it plugs front into itself"),
    (Neighbours("front", {}, attached=False), "it says front is not part of the robot"),
])
def test_a_connector_handshake_a_module_cannot_trust_is_refused(plugged, problem):
    from module_agent.__main__ import neighbours_of

    assert neighbours_of(Neighbours("front", {"a.end": "spine", "b.left": "left"}), "front") == ["left", "spine"]
    with pytest.raises(MessageError, match=re.escape(problem)):
        neighbours_of(plugged, "front")


class KeyNoting:
    """Stands in for a Zenoh session: notes the keys declared and undeclared."""

    def __init__(self):
        self.declared: list[str] = []
        self.undeclared: list[str] = []

    def declare_keyexpr(self, key: str) -> str:
        self.declared.append(key)
        return key

    def undeclare(self, key: str) -> None:
        self.undeclared.append(key)


def a_front_that_left_was_plugged_into_and_unplugged_from() -> ModuleProcess:
    """Module front's shell, without a bus: left and spine plugged in at tick 10, then left unplugged."""
    process = ModuleProcess.__new__(ModuleProcess)
    process.me, process.robot, process.session, process.next_tick = "front", "robot", KeyNoting(), 10
    process.neighbours, process.live, process.latest_clock, process.link_since = [], set(), {}, {}
    process.pub_clock, process.unplugged, process.clocks = {}, set(), {}
    process.inbox = Inbox()
    process.controller = ModuleController("front", [], CpgConfig(), SpsaLearner(np.full(9, 0.5),
                                          np.random.default_rng(0), SpsaConfig()), TICKS, 0.02)
    process._rewire(Neighbours("front", {"a.end": "spine", "b.left": "left"}))
    process._rewire(Neighbours("front", {"a.end": "spine"}))
    return process


def test_the_clock_link_to_an_unplugged_neighbour_is_undeclared():
    """Hot-plugging again and again must not pile up key declarations in the session."""
    process = a_front_that_left_was_plugged_into_and_unplugged_from()
    link = {n: keys.clock_link_key("robot", "front", n) for n in ("left", "spine")}
    assert sorted(process.session.declared) == [link["left"], link["spine"]]
    assert process.session.undeclared == [link["left"]]
    assert list(process.pub_clock) == ["spine"]


def test_a_clock_state_an_unplugged_neighbour_sent_before_it_heard_of_the_rewire_is_let_go(caplog):
    """It is on its way as the rewire lands: no malformed message, no warning. A module that
    never was a neighbour is still refused."""
    from bus.schema import ClockState

    process = a_front_that_left_was_plugged_into_and_unplugged_from()
    process._dispatch(keys.clock_link_key("robot", "left", "front"), ClockState("left", "front", 11, 1.0, 0.0).encode())
    assert process.inbox.dropped == 0 and "dropped" not in caplog.text and process.clocks == {}
    process._dispatch(keys.clock_link_key("robot", "hind", "front"), ClockState("hind", "front", 11, 1.0, 0.0).encode())
    assert process.inbox.dropped == 1 and "not from a neighbour of front" in caplog.text


def a_process_at_its_window_start(tmp_path) -> ModuleProcess:
    """The shell's bookkeeping, without a bus, with its status reports noted."""
    process = a_bare_process()
    process.me, process.n_ticks, process.unrewarded = "m", 4 * TICKS, 0
    process.settings = type("Settings", (), {"ticks_per_window": TICKS, "seed": 3})()
    process.checkpoint_path = tmp_path / "m.json"
    process.pub_status = CheckpointReadingSender(process.checkpoint_path)
    process.inbox = type("NoInbox", (), {"dropped": 0})()
    return process


def test_a_checkpoint_that_cannot_be_written_is_given_up_and_the_gait_runs_on(tmp_path, caplog, monkeypatch):
    """A full disk must not end the module (the world would lock its joints): it runs on and
    reports its windows, without checkpoints, and leaves no older one to be resumed from."""
    import errno
    import os

    import module_agent.__main__ as module_main

    def disk_full(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    process = a_process_at_its_window_start(tmp_path)
    older = process.checkpoint_path
    older.write_text("{}")  # an older checkpoint, behind what it will report
    monkeypatch.setattr(module_main, "write_json_atomic", disk_full)
    process.controller.on_tick(0, {}, None)
    process._start_window()
    assert process.checkpoint_path is None and not older.exists()
    assert [status[0] for status in process.pub_status.sent] == [0]
    assert "cannot write the checkpoint" in caplog.text and "going on without checkpoints" in caplog.text


def test_a_checkpoint_says_which_module_of_which_run_wrote_it_and_only_that_one_resumes_it(tmp_path):
    """A copied file would draw another module's random stream (correlated perturbations, which
    the launcher refuses for the ids of one robot), and another run's file that run's stream."""
    from module_agent.__main__ import check_written_by, read_checkpoint

    process = a_process_at_its_window_start(tmp_path)
    process.controller.on_tick(0, {}, None)
    process._start_window()
    checkpoint = read_checkpoint(process.checkpoint_path)
    check_written_by(checkpoint, "m", 3)
    for module, seed in (("front", 3), ("m", 4)):
        with pytest.raises(ValueError, match=re.escape(f"module m of a run with seed 3 wrote it, where this is "
                                                       f"module {module} of a run with seed {seed}")):
            check_written_by(checkpoint, module, seed)


def test_a_module_started_at_the_runs_end_stops_without_a_report(tmp_path):
    """It ran no window, so it has none to report (it was restarted as the run ended)."""
    from bus.schema import Tick

    process = a_process_at_its_window_start(tmp_path)
    process.rewards, process.broadcaster_up, process.link_since = {}, True, {}
    process.step(Tick(process.n_ticks, 0.4))
    assert process.stopped and process.pub_status.sent == []


def test_a_tick_far_behind_the_last_one_run_ends_the_process_as_one_of_another_run(tmp_path):
    """A world of a new run (this module's launcher was killed, and the module left running),
    or this module resumed a checkpoint ahead of it. Waiting on, it sent set-points and
    checkpoints into the new run once that world reached its tick, as a second process of
    the module there."""
    from bus.runtime import Unusable

    process = a_process_at_its_window_start(tmp_path)
    process.controller.on_tick(50, {}, None)
    with pytest.raises(Unusable, match="tick 3 after tick 50: the world is not the one this process ran with"):
        run_ticks(process, [[49], [3], [4]], step=process.step)


def test_a_tick_just_behind_the_last_one_run_is_only_not_run_again(tmp_path):
    process = a_process_at_its_window_start(tmp_path)
    process.controller.on_tick(50, {}, None)
    assert run_ticks(process, [[49], [51]], step=lambda tick: process.controller.on_tick(tick.tick, {})) == [51]


def test_a_world_that_goes_away_is_warned_of(tmp_path, caplog):
    """A module started by hand on another host would otherwise wait for ticks without a word."""
    from bus.runtime import ALIVE, GONE

    process = a_process_at_its_window_start(tmp_path)
    world = keys.liveliness_key("r", "world", "world")
    process._dispatch(world, ALIVE)
    assert "world" not in caplog.text
    process._dispatch(world, GONE)
    assert "the world's liveliness token is gone; waiting for its ticks (or the launcher's stop)" in caplog.text


def test_a_world_that_comes_up_again_is_asked_whether_it_serves_this_modules_run(tmp_path, monkeypatch, caplog):
    """The next run's world, on a shared router after this module's launcher was killed: the
    module, left running, waited for ticks and ran that world's as its own (before its tick 2,
    no tick went back, which is the other sign of it). Its ticks wait until the world answers."""
    import logging

    import module_agent.__main__ as module_main
    from bus.runtime import ALIVE, GONE, Unusable
    from bus.schema import Settings

    answers: list[str | None] = []  # each query's answer: the run served, or None for none in time

    def query(session, key, cls, timeout_s):
        assert timeout_s == module_main.RUN_CHECK_S
        if (answer := answers.pop(0)) is None:
            raise TimeoutError("no answer")
        return Settings(json.dumps({"run": answer}))

    monkeypatch.setattr(module_main, "query", query)
    process = a_process_at_its_window_start(tmp_path)
    process.session, process.robot = None, "r"
    world = keys.liveliness_key("r", "world", "world")
    process._dispatch(world, ALIVE)  # this run's world, as it came up
    assert not process.run_unconfirmed
    process._dispatch(world, GONE)
    process._dispatch(world, ALIVE)
    assert process.run_unconfirmed and answers == [], "asked from the loop, not the dispatch"
    answers += [None, "run-a"]  # a flaky link: the same world again, slow to answer at first
    with caplog.at_level(logging.INFO, logger="module_agent"):
        assert run_ticks(process, [[0], [1], [2]]) == [1, 2], "no tick run before the world answered"
    assert "has not said which run it serves within 5 s; its ticks wait" in caplog.text
    assert "the world is back" in caplog.text and not process.run_unconfirmed
    process.stopped = False  # as run_ticks left it
    process._dispatch(world, GONE)
    process._dispatch(world, ALIVE)
    answers.append("run-b")
    with pytest.raises(Unusable, match=r"^the world that came up serves another run \(run-b; this process ran in run-a\)"):
        run_ticks(process, [[3]])


def test_a_wait_ends_at_its_deadline_not_at_the_next_50_ms_poll(monkeypatch, caplog):
    """Realtime waits half a control period (10 ms) for a reward; a 50 ms poll made it 50."""
    import module_agent.__main__ as module_main
    from tests.shared import FakeClock

    clock = FakeClock()
    monkeypatch.setattr(module_main.time, "monotonic", clock)
    process = a_bare_process("realtime")

    def pump(timeout_s):
        clock.now_s += timeout_s  # nothing came

    process._pump = pump
    assert not process._wait_for(lambda: False, "the reward of window 3", 0.01)
    assert clock.now_s == pytest.approx(0.01)
    assert "gave up waiting for the reward of window 3 after 0.01 s" in caplog.text


def test_a_ticks_waits_for_the_reward_and_the_clocks_together_end_by_the_longer_of_the_two_limits(
        tmp_path, monkeypatch, caplog):
    """A slow broadcaster and a neighbour gone silent in one tick: 1.5 s for the reward and then
    1 s for the clocks would be 2.5 s, past the world's 2 s, and the world would lock this
    healthy module. What the reward took comes off the clocks' wait."""
    import module_agent.__main__ as module_main
    from bus.schema import Tick
    from tests.shared import FakeClock

    clock = FakeClock()
    monkeypatch.setattr(module_main.time, "monotonic", clock)
    process = a_process_at_its_window_start(tmp_path)
    process.rewards, process.broadcaster_up, process.clocks = {}, True, {}
    process.neighbours, process.live, process.link_since = ["front"], {"front"}, {"front": 0}
    process.latest_clock = {"front": (TICKS - 2, (1.0, 0.0))}  # heard from lately: its clock is waited for
    process.pub_setpoints, process.pub_clock = SimpleNamespace(put=lambda payload: None), {}
    process.checkpoint_path = None

    def pump(timeout_s):
        clock.now_s += timeout_s  # nothing comes

    process._pump = pump
    for tick in range(TICKS):
        process.controller.on_tick(tick, {}, None)
    process.step(Tick(TICKS, 0.02 * TICKS))  # window 0 ends: its reward is waited for, then front's clock
    assert clock.now_s == pytest.approx(1.5)
    assert "gave up waiting for the reward of window 0 after 1.5 s" in caplog.text
    assert f"gave up waiting for clocks of tick {TICKS - 1} after 0 s" in caplog.text
