"""The Zenoh launcher's supervisor notices a dead process on time even while reports keep
arriving without a pause, restarts what may be restarted (a module from its checkpoint, if it
has one, at most MAX_RESTARTS times), and gives up on a world that is gone or a broadcaster
that is not restarted."""

from pathlib import Path
from types import SimpleNamespace

import pytest
import zenoh

from bus import keys
from launch.cli import EngineError
from launch.distributed import (CHECK_INTERVAL_S, GONE_GRACE_S, HUNG_AFTER_S, MAX_RESTARTS, WORLD_END_UNHEARD, Children,
                                NeverSilent, TokenWatch, child_gone, last_error, let_children_end, router_link_gone,
                                supervise, wait_for_external_world)
from tests.shared import FakeClock


class FakeProcess:
    def __init__(self, returncode=None):
        self.returncode = returncode

    def poll(self):
        return self.returncode


class FakeChildren:
    def __init__(self):
        self.procs = {"world": FakeProcess(), "reward": FakeProcess(returncode=-9)}
        self.restarts: dict[str, int] = {}

    def running_modules(self) -> set[str]:
        return set()

    def exited_early(self) -> list[str]:
        return [name for name, p in self.procs.items() if p.poll() not in (None, 0)]

    def restart(self, name, log_dir) -> None:
        self.restarts[name] = self.restarts.get(name, 0) + 1
        self.procs[name] = FakeProcess(self.returncode_after_restart)

    returncode_after_restart = None


INFO = "2026-12-24 03:18:59,090 INFO world bus.session: zenoh session 2d29 open"


@pytest.mark.parametrize("log, error", [
    (f"{INFO}\nWARNING: Nan in QACC.\n\nTraceback (most recent call last):\n  File \"w.py\", line 1\n"
     "world_sim.world.SimulationDiverged: the physics diverged (NaN/Inf acceleration) at t = 2.18 s\n",
     "world_sim.world.SimulationDiverged: the physics diverged (NaN/Inf acceleration) at t = 2.18 s"),
    (f"{INFO}\n2026-12-24 03:19:03,151 ERROR world bus.runtime: no answer on roombots/type1/settings\n{INFO}\n",
     "no answer on roombots/type1/settings"),
    (f"{INFO}\n2026-12-24 03:19:03,151 WARNING world world_sim: slow\n\n", None),
    ("", None),
])
def test_the_last_error_of_a_log_is_its_last_line_that_is_no_info(tmp_path, log, error):
    (tmp_path / "world.log").write_text(log)
    assert last_error(tmp_path / "world.log") == error


def test_a_world_that_crashed_is_reported_with_its_error_and_one_killed_without(tmp_path):
    (tmp_path / "world.log").write_text(f"{INFO}\nworld_sim.world.SimulationDiverged: the physics diverged\n")
    children = FakeChildren()
    gone = child_gone(children, "world", "the world process", tmp_path)
    assert gone() is None
    children.procs["world"] = FakeProcess(returncode=1)
    assert gone() == (f"the world process exited with code 1 (world_sim.world.SimulationDiverged: the physics "
                      f"diverged); see {tmp_path / 'world.log'}")
    children.procs["world"] = FakeProcess(returncode=-9)  # a signal: the log's last error is not why
    assert gone() == f"the world process exited with code -9 (SIGKILL); see {tmp_path / 'world.log'}"
    children.procs["world"] = FakeProcess(returncode=0)  # before the run's end
    assert gone() == f"the world process exited with code 0; see {tmp_path / 'world.log'}"
    heard = child_gone(children, "world", "the world process", tmp_path, ended_well=WORLD_END_UNHEARD)
    assert heard() == ("the world process finished, but the launcher did not get its last messages in time (was the "
                       f"launcher stopped, or its host too busy to read them?); see {tmp_path / 'world.log'}")
    assert last_error(tmp_path / "no.log") is None


class BusyInbox:
    """A report (undecodable, so dropped) every 10 ms of the fake clock, never a pause."""

    def __init__(self, clock: FakeClock):
        self.clock = clock
        self.dropped = 0

    def get(self, timeout_s):
        self.clock.now_s += 0.01
        return "roombots/robot/reward", b"\xc1"

    def drop(self, key, error) -> None:
        self.dropped += 1

    queued: list[tuple[str, bytes]] = []
    """What pending() takes: nothing, unless a test queues it."""

    def pending(self) -> list[tuple[str, bytes]]:
        taken, self.queued = self.queued, []
        return taken


class FakeCollector:
    """A run that ends after a given wall time."""

    attached: list[str] = []
    detached: set[str] = set()
    finished_at = None

    def __init__(self, clock: FakeClock, ends_at_s: float):
        self.clock = clock
        self.ends_at_s = ends_at_s
        self.flushes = 0
        self.heard: list[str] = []
        """The reports and restarts it was given, in order."""

    def restarted(self, module: str) -> None:
        self.heard.append(f"restarted {module}")

    def on_status(self, status) -> None:
        self.heard.append(f"status of {status.module}'s window {status.window}")

    def done(self, modules) -> bool:
        return self.clock.now_s >= self.ends_at_s

    def flush_estimates(self) -> None:
        self.flushes += 1

    def halted(self) -> str | None:
        return None

    def unfinished(self, modules) -> set[str]:
        return set()

    def on_reward(self, reward) -> None:
        raise AssertionError("the inbox's reports do not decode")


class FakeRecorder:
    heard_until_s = 12.5
    out_dir = Path("/runs/this-run")

    def __init__(self, clock: FakeClock):
        self.clock = clock
        self.events: list[tuple[float, str, dict]] = []

    def event(self, t_s, name, **fields) -> None:
        self.events.append((self.clock.now_s, name, fields))


def test_a_dead_broadcaster_is_restarted_while_reports_stream_in(tmp_path):
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    collector, recorder = FakeCollector(clock, ends_at_s=5.0), FakeRecorder(clock)
    supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
              start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    assert [(name, fields) for _, name, fields in recorder.events] == [("process_restarted", {"process": "reward"})]
    assert recorder.events[0][0] <= CHECK_INTERVAL_S + 0.01
    assert inbox.dropped > 400
    assert collector.flushes >= 5.0 / CHECK_INTERVAL_S - 1


def test_the_collector_is_told_of_a_restarted_module_after_its_former_process_reports(tmp_path):
    """Its reports of windows its former process reported may differ (Collector.restarted):
    a last report still queued must count among the former process's."""
    from bus.schema import Status

    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs["module-world"] = FakeProcess(returncode=-9)  # a module may be named "world"
    inbox.queued = [(keys.status_key("robot", "world"), Status("world", 7, "minus", 3, (0.5,) * 9, (0.5,) * 9, False, 0).encode())]
    collector, recorder = FakeCollector(clock, ends_at_s=1.0), FakeRecorder(clock)
    supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
              start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    assert children.restarts == {"reward": 1, "module-world": 1}
    assert collector.heard == ["status of world's window 7", "restarted world"], "and none for the broadcaster"


@pytest.mark.parametrize("handed_over_by", ["get", "pending"])  # the main loop's, or a restart's
def test_a_report_taken_from_the_inbox_as_a_stop_lands_is_handled_before_the_stop(tmp_path, handed_over_by):
    """A Ctrl-C that came as the inbox handed a report over lost it: its module's θ row of that
    iteration was missing, though the report had come in."""
    import os
    import signal

    from bus.schema import Status

    left = keys.status_key("robot", "left"), Status("left", 6, "plus", 3, (0.5,) * 9, (0.5,) * 9, False, 0).encode()

    class InboxHandingOverAsTheStopLands(BusyInbox):
        def hand_over(self):
            os.kill(os.getpid(), signal.SIGINT)  # handled at the next bytecode: in the return, or just after
            return left

        def get(self, timeout_s):
            return self.hand_over() if handed_over_by == "get" else super().get(timeout_s)

        def pending(self):
            return [self.hand_over()] if handed_over_by == "pending" else []

    clock = FakeClock()
    children, inbox = FakeChildren(), InboxHandingOverAsTheStopLands(clock)
    children.procs["module-left"] = FakeProcess(returncode=-9)
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                      start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert collector.heard[0] == "status of left's window 6"


def test_a_world_gone_before_the_end_stops_the_run_after_the_grace(tmp_path):
    """However the world is watched (its process, or the token of one started by hand), the
    reason it gives ends the run once the world has been gone for GONE_GRACE_S."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs.pop("reward")
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    gone_from_s = 1.0

    def world_gone():
        return "the world's liveliness token is gone" if clock.now_s >= gone_from_s else None

    with pytest.raises(EngineError, match="before the run completed, the world's liveliness token is gone"):
        supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=world_gone, clock=clock)
    assert gone_from_s + GONE_GRACE_S < clock.now_s <= gone_from_s + GONE_GRACE_S + 2 * CHECK_INTERVAL_S


def test_a_world_back_within_the_grace_gets_the_whole_grace_when_it_goes_again(tmp_path):
    """A token lost for a moment (a flaky link to a world on another host) is forgiven; the
    grace of a later loss counts from that loss, not from the first."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs.pop("reward")
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    first_loss_s, second_loss_s = (1.0, 1.0 + GONE_GRACE_S / 2), (10.0, 60.0)

    def world_gone():
        gone = any(start <= clock.now_s < end for start, end in (first_loss_s, second_loss_s))
        return "the world's liveliness token is gone" if gone else None

    with pytest.raises(EngineError, match="before the run completed, the world's liveliness token is gone"):
        supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=world_gone, clock=clock)
    assert second_loss_s[0] + GONE_GRACE_S < clock.now_s <= second_loss_s[0] + GONE_GRACE_S + 2 * CHECK_INTERVAL_S


@pytest.mark.parametrize("world_finished", [False, True])
def test_a_lost_router_is_blamed_before_the_world_it_cut_off(tmp_path, world_finished):
    """A router given by --router that died left every process waiting for ever: the world,
    cut off, locked every module as lost and waited for messages that could not come. Its
    loss ends the run after the grace, also once the world has finished (the last reports
    cannot come either), and the world's loss with it is laid on the router."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs.pop("reward")
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    collector.finished_at = 1800.0 if world_finished else None
    lost_s = 1.0

    def router_gone():
        return "the launcher lost its link to the router tcp/10.0.0.1:7447" if clock.now_s >= lost_s else None

    def world_gone():
        return "the world's liveliness token is gone" if clock.now_s >= lost_s else None

    with pytest.raises(EngineError, match="before the run completed, the launcher lost its link to the router "
                                          "tcp/10.0.0.1:7447; results up to then are kept in /runs/this-run"):
        supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=world_gone,
                  router_gone=router_gone, clock=clock)
    assert lost_s + GONE_GRACE_S < clock.now_s <= lost_s + GONE_GRACE_S + 2 * CHECK_INTERVAL_S


def test_a_router_lost_just_after_the_world_gets_its_own_grace_before_it_is_blamed(tmp_path):
    """The two losses had one grace timer: a router lost 1.9 s after the world was blamed 0.1 s
    later, before a link back within its grace could be seen."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs.pop("reward")
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    world_lost_s, router_lost_s = 1.0, 1.0 + 0.9 * GONE_GRACE_S

    def router_gone():
        return "the launcher lost its link to the router tcp/10.0.0.1:7447" if clock.now_s >= router_lost_s else None

    def world_gone():
        return "the world's liveliness token is gone" if clock.now_s >= world_lost_s else None

    with pytest.raises(EngineError, match="before the run completed, the launcher lost its link to the router"):
        supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=world_gone,
                  router_gone=router_gone, clock=clock)
    assert router_lost_s + GONE_GRACE_S < clock.now_s <= router_lost_s + GONE_GRACE_S + 2 * CHECK_INTERVAL_S


@pytest.mark.parametrize("answer", [None, b"\xc1"])  # none, or only malformed ones
def test_the_wait_for_a_world_started_by_hand_ends_once_the_router_is_gone(monkeypatch, tmp_path, answer):
    """With --router and --external-world, a router that died left the launcher waiting the
    whole EXTERNAL_START_S for a world that could no longer answer."""
    monkeypatch.setattr("launch.distributed.GONE_GRACE_S", 0.3)

    class Unanswered:
        def get(self, key, timeout):
            return [] if answer is None else [SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(
                to_bytes=lambda: answer)), err=None)]

    with pytest.raises(EngineError) as caught:
        wait_for_external_world(Unanswered(), "robot", tmp_path / "world.json",
                                router_gone=lambda: "the launcher lost its link to the router tcp/10.0.0.1:7447")
    assert str(caught.value) == "before a world answered, the launcher lost its link to the router tcp/10.0.0.1:7447"


def test_a_world_unheard_while_the_router_was_gone_gets_its_whole_grace_once_it_is_back(tmp_path):
    """Their tokens go together; the world's grace ran down with the router's, so a world
    not yet back 0.1 s after a router's blip of 1.9 s was blamed."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs.pop("reward")
    collector, recorder = FakeCollector(clock, ends_at_s=10.0), FakeRecorder(clock)

    def router_gone():
        return "the launcher lost its link to the router" if 1.0 <= clock.now_s < 1.0 + 0.95 * GONE_GRACE_S else None

    def world_gone():
        return "the world's liveliness token is gone" if 1.0 <= clock.now_s < 1.0 + 1.5 * GONE_GRACE_S else None

    supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
              start_module=lambda module: None, external_modules=False, world_gone=world_gone,
              router_gone=router_gone, clock=clock)
    assert clock.now_s >= 10.0, "the run went on to its end"


class FakeSessionInfo:
    def __init__(self, routers, peers):
        self.routers, self.peers = routers, peers

    def routers_zid(self):
        return list(self.routers)

    def peers_zid(self):
        return list(self.peers)


@pytest.mark.parametrize("linked_to", ["routers", "peers"])
def test_the_link_to_a_given_router_is_watched_through_the_launchers_session(linked_to):
    """A client session linked to a Zenoh peer given as --router lists it among its peers."""
    info = FakeSessionInfo([], [])
    getattr(info, linked_to).append("86d589fdc8ff0242f7a8e1ae9edc014a")
    gone = router_link_gone(type("FakeSession", (), {"info": info})(), "tcp/10.0.0.1:7447")
    assert gone() is None
    getattr(info, linked_to).clear()
    assert gone() == "the launcher lost its link to the router tcp/10.0.0.1:7447"


def test_the_secure_router_is_watched_by_its_exit_and_none_without_secure(tmp_path):
    children = FakeChildren()
    gone = child_gone(children, "router", "the secure router", tmp_path)
    assert gone() is None  # no router was started
    children.procs["router"] = FakeProcess()
    assert gone() is None
    children.procs["router"] = FakeProcess(returncode=-9)
    assert gone() == f"the secure router exited with code -9 (SIGKILL); see {tmp_path / 'router.log'}"
    children.procs["router"] = FakeProcess(returncode=-200)
    assert gone() == f"the secure router exited with code -200 (signal 200); see {tmp_path / 'router.log'}"


class KillableProcess(FakeProcess):
    def kill(self):
        self.returncode = -9

    def wait(self):
        return self.returncode


class Silent:
    """TokenWatch's interface: names ``name`` silent while ``when(now)``, until forgotten."""

    def __init__(self, clock: FakeClock, name: str, when):
        self.clock, self.name, self.when, self.forgotten = clock, name, when, False

    def __call__(self) -> list[str]:
        return [self.name] if self.when(self.clock.now_s) and not self.forgotten else []

    def forget(self, name: str) -> None:
        self.forgotten = self.forgotten or name == self.name


def test_a_silent_world_is_killed_and_its_death_ends_the_run(tmp_path):
    """A world stopped (SIGSTOP) or hung never exits: the run waited for ever."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs = {"world": KillableProcess()}
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    silent_from_s = 1.0
    with pytest.raises(EngineError, match="before the run completed, the world process exited with code -9"):
        supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False,
                  world_gone=child_gone(children, "world", "the world process", tmp_path),
                  silent=Silent(clock, "world", lambda now: now >= silent_from_s), clock=clock)
    assert silent_from_s + GONE_GRACE_S < clock.now_s <= silent_from_s + GONE_GRACE_S + 2 * CHECK_INTERVAL_S


class BothSilent(NeverSilent):
    def __call__(self) -> list[str]:
        return ["reward", "world"]


@pytest.mark.parametrize("lost, error, returncodes", [
    ("world", "the world process exited with code -9", [-9, None]),
    ("router", "the launcher lost its link to the router of --secure", [None, None]),
])
def test_a_child_whose_token_went_with_the_world_or_the_router_is_not_killed_for_it(tmp_path, lost, error,
                                                                                     returncodes):
    """In peer mode the launcher may hear the broadcaster through the world only, and without
    its router it hears nobody: tokens that go with theirs say nothing of the children. A
    stopped --secure router had the healthy world and broadcaster killed, the broadcaster blamed."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs = {"world": KillableProcess(), "reward": KillableProcess()}
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    with pytest.raises(EngineError, match=error):
        supervise(children, collector, inbox, recorder, restart_failed=False, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False,
                  world_gone=child_gone(children, "world", "the world process", tmp_path),
                  router_gone=(lambda: error) if lost == "router" else (lambda: None),
                  silent=BothSilent(), clock=clock)
    assert [p.returncode for p in children.procs.values()] == returncodes


def test_a_silent_broadcaster_is_killed_and_restarted(tmp_path):
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs["reward"] = KillableProcess()
    collector, recorder = FakeCollector(clock, ends_at_s=5.0), FakeRecorder(clock)
    supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
              start_module=lambda module: None, external_modules=False, world_gone=lambda: None,
              silent=Silent(clock, "reward", lambda now: now >= 1.0), clock=clock)
    assert children.restarts == {"reward": 1}  # not the new process: the old one's token went
    assert [name for _, name, _ in recorder.events] == ["process_restarted"]


def test_a_world_silent_after_it_finished_is_left_to_end(tmp_path):
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs = {"world": KillableProcess()}
    collector, recorder = FakeCollector(clock, ends_at_s=5.0), FakeRecorder(clock)
    collector.finished_at = 0.0
    supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
              start_module=lambda module: None, external_modules=False, world_gone=lambda: None,
              silent=Silent(clock, "world", lambda now: True), clock=clock)
    assert children.procs["world"].returncode is None


class FakeLiveliness:
    def __init__(self):
        self.callbacks = {}

    def declare_subscriber(self, key, callback, history):
        assert history  # a token up before the launcher looked counts
        self.callbacks[key] = callback
        return object()


def test_a_token_gone_for_longer_than_a_process_takes_to_end_names_it_silent():
    clock = FakeClock()
    liveliness = FakeLiveliness()
    silent = TokenWatch(type("FakeSession", (), {"liveliness": lambda self: liveliness})(), "robot", clock)
    world = liveliness.callbacks[keys.liveliness_key("robot", "world", "world")]
    reward = liveliness.callbacks[keys.liveliness_key("robot", "reward", "reward")]
    put, delete = (SimpleNamespace(kind=kind) for kind in (zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE))
    assert not silent.up("world")  # a world started by hand that has not shown its token is gone
    world(put), reward(put)
    reward(delete)
    clock.now_s += HUNG_AFTER_S - 0.1
    assert silent() == [] and silent.up("world") and not silent.up("reward")
    world(delete)
    assert not silent.up("world")
    clock.now_s += 0.2
    assert silent() == ["reward"]
    reward(put)  # a restarted one
    clock.now_s += HUNG_AFTER_S
    assert silent() == ["world"]
    silent.forget("world")
    assert silent() == []
    world(delete)  # the former process's token, its going heard late: not the new process's
    clock.now_s += HUNG_AFTER_S + 1
    assert silent() == []
    world(put), world(delete)  # the new one's, gone
    clock.now_s += HUNG_AFTER_S + 1
    assert silent() == ["world"]


def test_a_dead_broadcaster_not_restarted_ends_the_run(tmp_path):
    """Without the broadcaster no window is measured: a run that goes on is no run."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    with pytest.raises(EngineError, match=r"the reward broadcaster exited with code -9 \(SIGKILL\); see .*reward\.log"):
        supervise(children, collector, inbox, recorder, restart_failed=False, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    assert clock.now_s <= 2 * CHECK_INTERVAL_S


def test_a_process_that_keeps_dying_is_given_up_after_its_restarts(tmp_path):
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.returncode_after_restart = 1
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    (tmp_path / "reward.log").write_text(f"{INFO}\nTraceback (most recent call last):\n  File ...\nKeyError: 'robot'\n")
    with pytest.raises(EngineError, match=f"reward exited with code 1 after {MAX_RESTARTS} restarts "
                                          r"\(KeyError: 'robot'\); see .*reward\.log; results"):
        supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    assert children.restarts == {"reward": MAX_RESTARTS}
    assert [name for _, name, _ in recorder.events] == ["process_restarted"] * MAX_RESTARTS


@pytest.mark.parametrize("restart_failed", [False, True])
@pytest.mark.parametrize("ends_at_s", [60.0, 0.0])
def test_a_module_that_found_its_input_unusable_ends_the_run_even_with_restarts(tmp_path, restart_failed, ends_at_s):
    """Exit code 2: its settings or checkpoint, not the process, failed (oscillators that
    diverge, say); a restart would end alike, and without one the robot would run on limp.
    At the run's end (ends_at_s 0: the run is over before any check) its learner may have
    failed on the last reward, and the other modules' final reports made the run done."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs = {"world": FakeProcess(), "reward": FakeProcess(), "module-front": FakeProcess(returncode=2)}
    collector, recorder = FakeCollector(clock, ends_at_s=ends_at_s), FakeRecorder(clock)
    (tmp_path / "module-front.log").write_text(f"{INFO}\n2026-12-24 04:10:00,000 ERROR module bus.runtime: module "
                                               "front's oscillators diverged (NaN/Inf) at tick 2\n")
    with pytest.raises(EngineError, match=r"^module-front exited with code 2 \(module front's oscillators diverged "
                                          r"\(NaN/Inf\) at tick 2\); see .*module-front\.log; results up to then are kept in "
                                          r"/runs/this-run$"):
        supervise(children, collector, inbox, recorder, restart_failed=restart_failed, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    assert children.restarts == {}


def test_a_module_that_halted_ends_the_run_with_its_reason_as_the_in_process_engine_does(tmp_path):
    """Its process waits for the stop, its token up: no exit code says it, and the world
    records no loss."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs = {"world": FakeProcess(), "reward": FakeProcess(), "module-front": FakeProcess()}
    collector, recorder = FakeCollector(clock, ends_at_s=60.0), FakeRecorder(clock)
    collector.halted = lambda: "learner 'x' failed in observe (x.py:3): KeyError: 'best'"
    with pytest.raises(EngineError, match=r"^learner 'x' failed in observe \(x.py:3\): KeyError: 'best'; results up to "
                                          r"then are kept in /runs/this-run$"):
        supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
                  start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    assert children.restarts == {} and clock.now_s <= 2 * CHECK_INTERVAL_S


def test_the_process_of_a_module_detached_meanwhile_is_not_restarted(tmp_path):
    """The world would refuse it (the robot no longer has the module) and it would die again."""
    clock = FakeClock()
    children, inbox = FakeChildren(), BusyInbox(clock)
    children.procs["reward"] = FakeProcess()
    children.procs["module-left"] = FakeProcess(returncode=1)
    collector, recorder = FakeCollector(clock, ends_at_s=5.0), FakeRecorder(clock)
    collector.detached = {"left"}
    supervise(children, collector, inbox, recorder, restart_failed=True, log_dir=tmp_path,
              start_module=lambda module: None, external_modules=False, world_gone=lambda: None, clock=clock)
    assert children.restarts == {} and recorder.events == []


@pytest.mark.parametrize("flag, hint", [("--connect", True), ("--listen", False)])
def test_a_launcher_that_cannot_reach_a_given_router_asks_whether_one_listens_there(monkeypatch, flag, hint):
    from launch import distributed

    def unreachable(make_config):
        raise zenoh.ZError("Unable to connect to any of [Single(tcp/127.0.0.1:7657)]!  at /root/.cargo/x/orchestrator.rs:447.")

    monkeypatch.setattr(distributed, "open_retrying", unreachable)
    network = distributed.Network("tcp/127.0.0.1:7657", None, [flag, "tcp/127.0.0.1:7657"], [])
    with pytest.raises(EngineError) as caught:
        network.launcher_session()
    assert str(caught.value) == ("cannot open a Zenoh session to tcp/127.0.0.1:7657: Unable to connect to any of "
                                 "[Single(tcp/127.0.0.1:7657)]!" + ("; is a Zenoh router (roombots router) listening "
                                                                      "there?" if hint else ""))


def test_a_child_that_ignores_its_stop_is_killed_after_the_grace_time(monkeypatch, caplog):
    """A hung or stopped process must not outlive the launcher's clean-up, and is named when
    it is killed, in one line for all (a stopped --secure router left each of eight waiting on
    it, with a line each); one that obeys is not killed."""
    import signal
    import subprocess
    import sys

    monkeypatch.setattr("launch.distributed.STOP_GRACE_S", 0.5)
    deaf = "import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print(flush=True); time.sleep(60)"
    children = Children()
    for name in ("deaf", "deaf-too"):
        children.procs[name] = subprocess.Popen([sys.executable, "-c", deaf], stdout=subprocess.PIPE)
    children.procs["obeying"] = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        for name in ("deaf", "deaf-too"):
            children.procs[name].stdout.readline()  # its handler is in place
        children.stop()
        assert children.procs["deaf"].returncode == children.procs["deaf-too"].returncode == -signal.SIGKILL
        assert children.procs["obeying"].returncode == -signal.SIGTERM
        assert [r.getMessage() for r in caplog.records if "killed" in r.getMessage()] == [
            "deaf, deaf-too did not end within 0.5 s of the stop: killed"]
    finally:
        for proc in children.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_the_world_has_ended_before_the_other_processes_are_stopped(tmp_path):
    """The world records a module whose process ends as lost: stopped together, a run
    stopped over a shared router recorded four module_lost faults now and then."""
    import subprocess
    import sys

    # Each writes when its SIGTERM came; the world takes 0.3 s more to end.
    script = ("import signal, sys, time\n"
              "def end(*_):\n"
              "    open(sys.argv[1], 'w').write(str(time.monotonic())); time.sleep(float(sys.argv[2])); sys.exit(0)\n"
              "signal.signal(signal.SIGTERM, end); print(flush=True); time.sleep(60)\n")
    children = Children()
    for name, ending_s in (("module-front", 0.0), ("world", 0.3), ("reward", 0.0)):
        children.procs[name] = subprocess.Popen([sys.executable, "-c", script, str(tmp_path / name), str(ending_s)],
                                                stdout=subprocess.PIPE)
    try:
        for proc in children.procs.values():
            proc.stdout.readline()  # its handler is in place
        children.stop()
        stopped_at_s = {name: float((tmp_path / name).read_text()) for name in children.procs}
        assert stopped_at_s["world"] + 0.3 < min(stopped_at_s["module-front"], stopped_at_s["reward"])
        assert {proc.returncode for proc in children.procs.values()} == {0}
    finally:
        for proc in children.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.parametrize("ends_after_s, stopped_after_s", [(0.3, 0.3), (60.0, 3.0)])
def test_the_clean_up_stops_the_modules_once_a_world_started_by_hand_has_ended(monkeypatch, ends_after_s,
                                                                                 stopped_after_s):
    """As with its own world (Children.stop): a world on another host recorded the modules as
    lost when their ends, at their SIGTERM, beat the stop to it. One that does not end within
    STOP_GRACE_S (3 s) is waited for no longer."""
    import math

    from bus.runtime import Inbox
    from launch.distributed import STOP_GRACE_S, _clean_up

    clock = FakeClock()

    def sleep(seconds: float) -> None:
        clock.now_s += seconds

    monkeypatch.setattr("launch.distributed.time", SimpleNamespace(monotonic=clock, sleep=sleep, time_ns=lambda: 0))
    put, stopped_at_s = [], []
    session = SimpleNamespace(put=lambda key, payload: put.append(key), close=lambda: None)
    children = SimpleNamespace(stop=lambda: stopped_at_s.append(clock.now_s))
    _clean_up("robot", children, session, None, Inbox(), SimpleNamespace(close=lambda: None),
              SimpleNamespace(extra_summary={}), external_world_up=lambda: clock.now_s < ends_after_s)
    assert put == [keys.control_key("robot")] and STOP_GRACE_S == 3.0
    assert math.isclose(stopped_at_s[0], stopped_after_s, abs_tol=0.051), stopped_at_s


def test_a_complete_run_waits_for_its_children_to_end_but_not_for_a_hung_module_or_the_router():
    """A module that sent no final report will not end on its own: waiting for it only
    delayed the run's end by OWN_EXIT_WAIT_S (the clean-up stops it)."""
    class Ending(FakeProcess):
        def __init__(self):
            super().__init__()
            self.waited = False

        def wait(self, timeout=None):
            self.waited = True

    children = Children()
    children.procs = {name: Ending() for name in ("router", "world", "reward", "module-spine", "module-world",
                                                  "module-front")}
    let_children_end(children, reported={"front"}, wait_s=1.0)  # a module may be named "world"
    assert {name for name, p in children.procs.items() if p.waited} == {"world", "reward", "module-front"}


def test_a_process_still_running_when_its_name_is_started_again_is_stopped_too(tmp_path):
    """A module detached and attached again before its first process ended: both processes
    are the launcher's, and neither may outlive its clean-up."""
    import signal

    children = Children()
    sleeper = ["timeit", "-n", "1", "-r", "1", "import time; time.sleep(60)"]
    started = []
    try:
        for _ in range(2):
            children.start("module-extra", sleeper, tmp_path)
            started.append(children.procs["module-extra"])
        children.stop()
        assert [proc.returncode for proc in started] == [-signal.SIGTERM, -signal.SIGTERM]
    finally:
        for proc in started:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_a_restart_is_of_the_latest_start_and_resumes_its_own_checkpoint_only_once_there_is_one(tmp_path):
    """A module attached again after its detach is a new module: its restart (--restart-failed)
    resumed its former life's checkpoint, and θ from before the detach. One that died before its
    first checkpoint is restarted without --resume, which would fail."""
    children = Children()
    first_life, second_life = tmp_path / "left.json", tmp_path / "life2" / "left.json"
    first_life.write_text("{}")

    def sleeper(life: str) -> list[str]:
        return ["timeit", "-n", "1", "-r", "1", f"import time; time.sleep(60)  # {life}"]

    try:
        children.start("module-left", sleeper("first"), tmp_path, checkpoint=first_life)
        children.restart("module-left", tmp_path)
        children.start("module-left", sleeper("second"), tmp_path, checkpoint=second_life)
        children.restart("module-left", tmp_path)
        second_life.parent.mkdir()
        second_life.write_text("{}")
        children.restart("module-left", tmp_path)
        assert [proc.args[2:] for proc in (*(p for _, p in children.superseded), children.procs["module-left"])] == [
            sleeper("first"), [*sleeper("first"), "--resume"], sleeper("second"), sleeper("second"),
            [*sleeper("second"), "--resume"]]
        assert children.restarts == {"module-left": 2}, "a life's restarts count towards its own MAX_RESTARTS"
    finally:
        children.stop()
