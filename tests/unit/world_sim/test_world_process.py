"""The world process without a session: the connector handshake (world/neighbours/<id>) and its run config."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from bus import keys
from bus.schema import Neighbours, Refusal, SetPoints
from tests.shared import FakeClock
from world_sim.__main__ import WorldProcess
from world_sim.morphology import load_morphology
from world_sim.morphosis import Change, by_tick


class RecordingQuery:
    """What _answer_neighbours sees of a zenoh.Query, keeping the replies."""

    def __init__(self, module: str):
        self.key_expr = keys.neighbours_key("robot", module)
        self.answers: list[Neighbours] = []
        self.refusals: list[Refusal] = []

    def reply(self, key: str, payload: bytes) -> None:
        assert key == self.key_expr
        self.answers.append(Neighbours.decode(payload))

    def reply_err(self, payload: bytes) -> None:
        self.refusals.append(Refusal.decode(payload))


def ask(module: str, changes: tuple[Change, ...] = (), world=None) -> RecordingQuery:
    world = world or SimpleNamespace(robot="robot", world=SimpleNamespace(morphology=load_morphology("type1")),
                                     changes=by_tick([(change, None) for change in changes]), handshaken=set())
    question = RecordingQuery(module)
    WorldProcess._answer_neighbours(world, question)
    return question


def test_a_module_of_the_robot_is_told_its_neighbours():
    question = ask("front")
    assert [answer.module for answer in question.answers] == ["front"] and question.refusals == []
    assert set(question.answers[0].connectors.values()) == {"spine"}


def test_a_module_the_robot_does_not_have_is_refused():
    question = ask("extra")
    assert question.answers == []
    assert [r.reason for r in question.refusals] == ["the robot has no module extra "
                                                     "(modules: front, hind, left, right, spine)"]


def test_a_module_an_attach_brings_later_waits_for_it():
    question = ask("extra", (Change("attach", "extra", 2000, "spine.a.left"),))
    assert question.answers == [] and question.refusals == []


def test_only_modules_that_had_their_neighbours_from_this_world_count_as_up(monkeypatch):
    """A module process left running by an earlier run (its launcher killed, on a shared router)
    keeps its token: counted up, it let the world start ticking before this run's modules came,
    and they were all locked at tick 0."""
    import world_sim.__main__ as world_main

    modules = ("spine", "front", "hind", "left", "right")
    monkeypatch.setattr(world_main, "alive", lambda session, robot, role: set(modules) if role == "module" else {"reward"})
    monkeypatch.setattr(world_main, "wait_until_read", lambda session, robot, timeout_s: True)  # its launcher is up
    world = SimpleNamespace(session=None, robot="robot", world=SimpleNamespace(morphology=load_morphology("type1")),
                            changes={}, handshaken=set(), modules=modules, stopped=False,
                            args=SimpleNamespace(startup_timeout=0.0))
    world._modules_up = lambda: WorldProcess._modules_up(world)
    world._pump = lambda timeout_s: None
    for module in modules[:-1]:
        ask(module, world=world)
    ask("extra", world=world)  # refused: no module of the robot
    with pytest.raises(TimeoutError, match="^not up after 0.0 s: right$"):
        WorldProcess.wait_for_processes(world)
    ask("right", world=world)
    WorldProcess.wait_for_processes(world)


def test_a_world_whose_processes_do_not_come_up_says_when_no_launcher_answers_either(monkeypatch):
    """A world started by hand again after its run's launcher had given the run up waited the
    whole start-up timeout, then named the robot's name as the likely cause."""
    import world_sim.__main__ as world_main

    monkeypatch.setattr(world_main, "alive", lambda session, robot, role: set())
    probes = []
    monkeypatch.setattr(world_main, "wait_until_read", lambda session, robot, timeout_s: probes.append(robot))
    world = SimpleNamespace(session=None, robot="robot", handshaken=set(), modules=("spine",), stopped=False,
                            args=SimpleNamespace(startup_timeout=0.0))
    world._modules_up = lambda: WorldProcess._modules_up(world)
    with pytest.raises(TimeoutError, match=r"^not up after 0.0 s: reward broadcaster, spine \(no launcher of the robot "
                                           r"'robot' answers: has its run ended\?\)$"):
        WorldProcess.wait_for_processes(world)
    assert probes == ["robot"]


def test_the_launcher_writes_every_key_a_world_checks_its_run_config_for():
    from launch.config import RunConfig
    from launch.distributed import world_spec
    from world_sim.__main__ import WORLD_SPEC_KEYS

    morphology = load_morphology("type1")
    assert set(world_spec(RunConfig(duration_s=10.0), morphology)) >= set(WORLD_SPEC_KEYS)


def test_world_json_carries_the_robot_itself_so_a_world_needs_no_morphology_file(tmp_path):
    from launch.config import RunConfig
    from launch.distributed import world_spec
    from world_sim.morphology import morphology_from

    path = tmp_path / "mine.json"
    path.write_text(json.dumps(load_morphology("type1").to_dict() | {"name": "mine"}))
    spec = json.loads(json.dumps(world_spec(RunConfig(duration_s=10.0, robot=str(path)), load_morphology(str(path)))))
    path.unlink()
    rebuilt = morphology_from(spec["morphology"], "world.json")
    assert rebuilt.to_dict() == load_morphology("type1").to_dict() | {"name": "mine"}


def test_in_realtime_the_ticks_after_an_attachments_wait_keep_to_the_period(monkeypatch):
    import world_sim.__main__ as world_main

    clock = FakeClock()
    monkeypatch.setattr(world_main.time, "monotonic", clock)
    monkeypatch.setattr(world_main.time, "perf_counter", clock)
    period_s, attach_tick, wait_s = 0.02, 5, 1.0
    released_at_s: dict[int, float] = {}

    def wait(timeout_s: float) -> None:
        clock.now_s += timeout_s

    def attach(tick: int) -> None:
        clock.now_s += wait_s  # the new module's process coming up

    world = SimpleNamespace(
        args=SimpleNamespace(sync="realtime"), n_ticks=12, config=SimpleNamespace(control_period_s=period_s),
        stopped=False, halted_by=None, failures=[], scheduled=set(), changes={attach_tick: ["attach"]},
        released_at_s=[0.0] * 13,
        world=SimpleNamespace(com_xy=lambda: (0.0, 0.0)), inbox=SimpleNamespace(dropped=0),
        pub_pose=SimpleNamespace(put=lambda payload: None),
        pub_tick=SimpleNamespace(put=lambda payload: released_at_s.setdefault(
            world_main.Tick.decode(payload).tick, clock.now_s)),
        _pump=wait, _apply=lambda tick, require_all: None, _step_physics=lambda: None, _changes=attach,
        _event=lambda event, **fields: None)
    world._release = lambda tick: WorldProcess._release(world, tick)
    WorldProcess.run(world)

    gaps_s = [released_at_s[t + 1] - released_at_s[t] for t in range(attach_tick, world.n_ticks)]
    assert min(gaps_s) > 0.9 * period_s, gaps_s


def test_set_points_for_a_tick_not_yet_released_are_dropped():
    """One for tick 2**63 would make its module count as on time for ever: hung, it would never
    be found unresponsive, and failed, it would rejoin at once."""
    from bus.runtime import Inbox
    from bus.schema import SetPoints
    from world_sim.attendance import Attendance

    inbox = Inbox()
    for tick in (3, 4, 2**63):
        inbox._queue.put((keys.setpoints_key("robot", "front"), SetPoints("front", tick, (0.0, 0.0, 0.0)).encode()))
    world = SimpleNamespace(robot="robot", inbox=inbox, modules=("front",), released=3, attendance=Attendance(),
                            stopped=False)
    WorldProcess._pump(world, 0.0)
    assert world.attendance.latest["front"].tick == 3 and inbox.dropped == 2


def pumped(messages: list[tuple[str, bytes]], released: int) -> tuple[SimpleNamespace, list[tuple[str, str]]]:
    """A world of modules front and hind, tick ``released`` out, after it has read ``messages``
    (key, payload); and the modules it failed, with why."""
    from bus.runtime import Inbox

    inbox = Inbox()
    for message in messages:
        inbox._queue.put(message)
    failed = []
    world = SimpleNamespace(robot="robot", inbox=inbox, modules=("front", "hind"), stopped=False, released=released,
                            halted_by=None, _fail=lambda module_id, why: failed.append((module_id, why)))
    WorldProcess._pump(world, 0.0)
    return world, failed


def test_a_module_that_ends_after_the_stop_is_not_lost_but_one_before_it_is():
    """A stopped run's modules end on their own; a stop a user gave a run over a shared router
    recorded them as module_lost faults when their ends came in just after it."""
    from bus.runtime import GONE
    from bus.schema import STOP, Control

    world, failed = pumped([(keys.liveliness_key("robot", "module", "front"), GONE),
                            (keys.control_key("robot"), Control(STOP).encode()),
                            (keys.liveliness_key("robot", "module", "hind"), GONE)], released=12)
    assert world.stopped and failed == [("front", "module_lost")]


def test_a_module_that_ends_before_the_first_tick_is_not_lost():
    """Restarted by hand while the run waited for another module, it was recorded as a fault
    whose joints were locked (module_lost, then module_rejoined, at t = 0), though the run
    equalled the in-process one: the world waits for it to come up again as for any other."""
    from bus.runtime import GONE

    _, failed = pumped([(keys.liveliness_key("robot", "module", "front"), GONE)], released=-1)
    assert failed == []


def test_a_failed_module_detached_and_plugged_in_again_is_a_fresh_one():
    """The world (World.detach) forgets its lock; the process must forget its --fail too, or
    the new module's process dying would leave it driven by its last set-points, unlocked, and
    its handshake, or the new process would count as up before it asked for its neighbours."""
    from world_sim.attendance import Attendance

    type1 = load_morphology("type1")
    world = SimpleNamespace(world=SimpleNamespace(morphology=type1, detach=lambda shape, module: None),
                            attendance=Attendance(), scheduled={"left"}, handshaken={"left", "spine"},
                            _tell_neighbours=lambda *a, **k: None, _event=lambda event, **fields: None)
    WorldProcess._change(world, Change("detach", "left", 250, None), type1.without("left"))
    assert world.scheduled == set() and world.handshaken == {"spine"}


class RecordingWorld:
    """What _fail, _rejoin and _apply use of a World, noting the locks, unlocks and targets."""

    def __init__(self):
        self.calls: list[tuple] = []
        self.targets: dict[str, tuple[float, ...]] = {}

    def set_targets(self, module_id: str, angles_rad) -> None:
        self.targets[module_id] = tuple(angles_rad)

    def joint_angles(self, module_id: str) -> tuple[float, float, float]:
        return {"front": (0.1, -0.2, 0.3), "hind": (0.4, 0.5, -0.6)}[module_id]

    def lock_module(self, module_id: str, angles) -> None:
        self.calls.append(("lock", module_id, tuple(angles)))

    def unlock_module(self, module_id: str) -> None:
        self.calls.append(("unlock", module_id))


def test_a_lost_module_is_locked_where_it_stands_and_unlocked_when_it_rejoins():
    """A module that --fail locked already stays locked at its initial angles when its process
    is lost and comes back; the events say which lock each got."""
    from world_sim.attendance import Attendance

    events = []
    world = SimpleNamespace(world=RecordingWorld(), attendance=Attendance(), scheduled={"hind"},
                            _event=lambda event, **fields: events.append((event, fields)))
    for module_id in ("front", "hind"):
        WorldProcess._fail(world, module_id, "module_lost")
    WorldProcess._fail(world, "front", "module_unresponsive")  # failed already: nothing more
    assert world.world.calls == [("lock", "front", (0.1, -0.2, 0.3))]
    assert events == [("module_lost", {"module": "front", "locked_at": "current", "angles_rad": [0.1, -0.2, 0.3]}),
                      ("module_lost", {"module": "hind", "locked_at": "initial"})]
    for module_id in ("front", "hind"):
        world.attendance.receive(SetPoints(module_id, 12, (0.0, 0.0, 0.0)))
    WorldProcess._rejoin(world, 12)
    assert world.world.calls[1:] == [("unlock", "front")]
    assert events[2:] == [("module_rejoined", {"module": "front"}), ("module_rejoined", {"module": "hind"})]


def test_a_realtime_world_behind_the_wall_clock_reads_its_inbox_before_it_finds_a_module_overdue(monkeypatch):
    """Behind the wall clock, the realtime loop skips its wait for the tick's time, where the
    inbox is read: set-points that came while the world stalled must count before a module is
    found overdue (they had answered every tick)."""
    import world_sim.__main__ as world_main
    from bus.runtime import Inbox
    from world_sim.attendance import Attendance

    clock = FakeClock()
    monkeypatch.setattr(world_main.time, "monotonic", clock)
    inbox = Inbox()
    for module in ("front", "hind"):
        inbox._queue.put((keys.setpoints_key("robot", module), SetPoints(module, 7, (0.1, 0.0, 0.0)).encode()))
    failed = []
    world = SimpleNamespace(robot="robot", inbox=inbox, modules=("front", "hind"), released=7, stopped=False,
                            halted_by=None, attendance=Attendance(), args=SimpleNamespace(deadline=2.0),
                            released_at_s=[clock.now_s] * 8, scheduled=set(), world=RecordingWorld(),
                            _fail=lambda module, event: failed.append(module), _event=lambda event, **fields: None)
    world._pump = lambda timeout_s: WorldProcess._pump(world, timeout_s)
    world._rejoin = lambda tick: WorldProcess._rejoin(world, tick)
    clock.now_s += 3.0  # the world stalled for longer than the deadline after releasing tick 7
    WorldProcess._apply(world, 7, require_all=False)
    assert failed == []
    assert world.world.targets == {"front": (0.1, 0.0, 0.0), "hind": (0.1, 0.0, 0.0)}


def test_a_control_period_written_as_an_integer_still_releases_ticks_at_float_times():
    from bus.schema import Tick
    from world_sim.world import WorldConfig

    sent: list[bytes] = []
    world = SimpleNamespace(config=WorldConfig(control_period_s=1, settle_s=0), released_at_s={},
                            pub_tick=SimpleNamespace(put=sent.append))  # 1 for 1.0 s, as a hand-written world.json may
    WorldProcess._release(world, 3)
    assert Tick.decode(sent[0]) == Tick(3, 3.0)


def waiting_world(monkeypatch, pump_step) -> tuple[SimpleNamespace, FakeClock, list[str]]:
    """A lockstep world of modules front and hind waiting for tick 7's set-points on a fake clock;
    ``pump_step(world, clock, timeout_s)`` is one step of its wait. Also returns what it failed."""
    import world_sim.__main__ as world_main
    from bus.runtime import Inbox
    from world_sim.attendance import Attendance

    clock = FakeClock()
    monkeypatch.setattr(world_main.time, "monotonic", clock)
    failed: list[str] = []
    world = SimpleNamespace(robot="robot", inbox=Inbox(), modules=("front", "hind"), released=7, stopped=False,
                            halted_by=None, attendance=Attendance(), args=SimpleNamespace(deadline=2.0),
                            scheduled=set(),
                            world=RecordingWorld(), _fail=lambda module, event: failed.append(module),
                            _event=lambda event, **fields: None)
    world._pump = lambda timeout_s: pump_step(world, clock, timeout_s)
    world._rejoin = lambda tick: WorldProcess._rejoin(world, tick)
    return world, clock, failed


def send_setpoints(world: SimpleNamespace, *modules: str) -> None:
    for module in modules:
        world.inbox._queue.put((keys.setpoints_key("robot", module), SetPoints(module, 7, (0.1, 0.0, 0.0)).encode()))


def test_a_lockstep_world_that_was_stopped_reads_its_inbox_before_it_finds_a_module_late(monkeypatch):
    """A world stopped (SIGSTOP, or descheduled) while it waited for a tick's set-points found
    every module late once it ran again, before it read the set-points that had come
    meanwhile: all five were locked as unresponsive and rejoined at once, five faults."""
    stopped_for_s = [5.0]

    def pump_step(world, clock, timeout_s: float) -> None:
        if stopped_for_s:  # stopped in this step; the set-points come meanwhile
            clock.now_s += stopped_for_s.pop()
            send_setpoints(world, "front", "hind")
            return
        clock.now_s += timeout_s
        WorldProcess._pump(world, timeout_s)

    world, _, failed = waiting_world(monkeypatch, pump_step)
    WorldProcess._apply(world, 7, require_all=True)
    assert failed == []
    assert world.world.targets == {"front": (0.1, 0.0, 0.0), "hind": (0.1, 0.0, 0.0)}


def test_a_lockstep_module_silent_for_the_deadline_is_found_late(monkeypatch):
    import world_sim.__main__ as world_main

    def pump_step(world, clock, timeout_s: float) -> None:
        clock.now_s += timeout_s
        WorldProcess._pump(world, timeout_s)

    world, clock, failed = waiting_world(monkeypatch, pump_step)
    send_setpoints(world, "front")
    WorldProcess._apply(world, 7, require_all=True)
    assert failed == ["hind"]
    assert 2.0 < clock.now_s <= 2.0 + 2 * world_main.LOCKSTEP_WAIT_STEP_S


def test_a_lockstep_world_finds_no_module_late_once_one_has_halted(monkeypatch):
    """The module that halted sends no set-points for the tick; the launcher's stop comes only
    after it has waited for the other modules' halts, which may take longer than the deadline."""
    from bus.schema import Halt

    def pump_step(world, clock, timeout_s: float) -> None:
        clock.now_s += timeout_s
        WorldProcess._pump(world, timeout_s)

    world, clock, failed = waiting_world(monkeypatch, pump_step)
    send_setpoints(world, "front")
    world.inbox._queue.put((keys.halt_key("robot", "hind"), Halt("hind", 7, "hind's oscillators diverged").encode()))
    WorldProcess._apply(world, 7, require_all=True)
    assert failed == [] and world.halted_by == "hind"
    assert clock.now_s < 1.0, "it stopped waiting for hind"


def test_a_halt_read_as_the_lockstep_deadline_passes_locks_nothing(monkeypatch):
    from bus.schema import Halt

    def pump_step(world, clock, timeout_s: float) -> None:
        clock.now_s += timeout_s
        if timeout_s == 0.0:  # the read of what came in the step past the deadline
            world.inbox._queue.put((keys.halt_key("robot", "hind"), Halt("hind", 7, "diverged").encode()))
        WorldProcess._pump(world, timeout_s)

    world, clock, failed = waiting_world(monkeypatch, pump_step)
    send_setpoints(world, "front")
    WorldProcess._apply(world, 7, require_all=True)
    assert failed == [] and world.halted_by == "hind" and clock.now_s > 2.0


def test_a_module_that_ends_after_a_halt_is_not_lost_and_a_forged_or_unreleased_halt_is_dropped():
    from bus.runtime import GONE
    from bus.schema import Halt

    world, failed = pumped([(keys.halt_key("robot", "hind"), Halt("front", 3, "forged").encode()),
                            (keys.halt_key("robot", "hind"), Halt("hind", 99, "a later run's").encode()),
                            (keys.halt_key("robot", "ghost"), Halt("ghost", 3, "a stranger's").encode()),
                            (keys.halt_key("robot", "front"), Halt("front", 3, "front's learner failed").encode()),
                            (keys.liveliness_key("robot", "module", "hind"), GONE)], released=3)
    assert world.halted_by == "front" and failed == [] and world.inbox.dropped == 3


def test_at_the_end_the_world_waits_for_the_robots_modules_only(monkeypatch):
    """A module detached before the end whose process still runs (hung) kept its token, and
    held the world's end for the whole wait."""
    import world_sim.__main__ as world_main

    asked = []

    def alive(session, robot, role):
        asked.append(role)
        return {"left"}  # its token stays for good

    monkeypatch.setattr(world_main, "alive", alive)
    world = SimpleNamespace(session=None, robot="robot", world=SimpleNamespace(module_ids=["spine", "front"]))
    WorldProcess.wait_for_modules_to_leave(world, timeout_s=2.0)
    assert asked == ["module"]
