"""The simulator process: ``python -m world_sim --robot R --run-config FILE``.

Owns the MuJoCo world and the morphology. Answers each module's connector handshake and
the settings query, publishes one tick per control period, applies the modules' set-points
and locks failed modules. In lockstep it waits for every module's set-points before it
steps; in realtime it is paced to the wall clock and waits for nobody, but locks a module
that leaves a tick unanswered for longer than the deadline.

When a module is attached or detached (the run config's "morphosis"), the world edits its
model between two physics steps, tells the modules plugged into it their new neighbours
(a query on their rewire key, answered once they have it), records the event (the launcher starts an
attached module's process when it sees it) and, for an attachment, waits for the new
module to come up before it releases the next tick.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from bus import keys
from bus.runtime import (HALT_WAIT_S, add_process_arguments, GONE, Inbox, Stop, configure_logging, exit_with_parent,
                         is_stop, run_process, stop_raised_on_signals, stopped_exit_code, wait_until_read)
from bus.schema import MAX_TICKS, Event, Halt, MessageError, Neighbours, Pose, Refusal, SetPoints, Settings, Tick
from bus.session import Sender
from bus.validate import count, missing_keys, positive_number, require_count
from world_sim.attendance import Attendance
from world_sim.morphology import Morphology, MorphologyError, morphology_from
from world_sim.morphosis import Change, by_tick, change_event, first_repeat, morphologies
from world_sim.world import World, WorldConfig, tick_timing

log = logging.getLogger("world_sim")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m world_sim",
        description="Simulate a Roombots robot in MuJoCo and serve it to module processes over Zenoh. "
                    "The run config is the JSON file `roombots run --engine zenoh` writes as DIR/world.json.",
    )
    parser.add_argument("--run-config", required=True, type=Path, metavar="FILE",
                        help="world settings: morphology, world config, failures, morphosis, n_ticks, settings served to modules")
    parser.add_argument("--sync", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: step when every module's set-points arrived; realtime: paced to the wall clock (default: lockstep)")
    parser.add_argument("--deadline", type=positive_number, default=2.0, metavar="SECONDS",
                        help="lockstep: longest wall time to wait for a module's set-points; realtime: longest a tick may "
                             "go unanswered; then the module is locked as unresponsive (default: 2)")
    add_process_arguments(parser, waits_for="all modules and the reward broadcaster to come up")
    return parser


def alive(session: zenoh.Session, robot: str, role: str) -> set[str]:
    """Idents of the processes of ``role`` whose liveliness token is up now."""
    found = set()
    for reply in session.liveliness().get(keys.liveliness_prefix(robot, role), timeout=1.0):
        if reply.ok is not None:
            try:
                found.add(keys.parse_key(str(reply.ok.key_expr)).ident)
            except ValueError:  # a stranger's token under the prefix, with an ident no process of ours has
                log.debug("ignored the liveliness token %s", reply.ok.key_expr)
    return found


LAUNCHER_PROBE_S = 2.0
"""How long a world whose processes did not come up asks whether its run's launcher answers (s)."""
LOCKSTEP_WAIT_STEP_S = 0.01
"""Wall seconds of one step of the lockstep wait for a tick's set-points (between two reads of the inbox)."""
LONGEST_WAIT_STEP_S = 0.1
"""The most one step of that wait counts towards --deadline, however long it took."""
MODULES_LISTED = 10
"""How many module ids a Refusal names (ids are up to 64 characters; a Refusal up to 1000)."""
WORLD_SPEC_KEYS = ("morphology", "world", "n_ticks", "serve")
"""What a --run-config (launch.distributed.world_spec) must hold."""


@dataclass(frozen=True)
class Schedule:
    """What world.json has happen when: the run's length, its failures (tick, module) in order
    and its morphosis (tick -> [(change, robot after it)])."""

    n_ticks: int
    failures: list[tuple[int, str]]
    changes: dict[int, list[tuple[Change, Morphology]]]

    @classmethod
    def of(cls, spec: dict, morphology: Morphology) -> Schedule:
        """ValueError (or KeyError, TypeError) naming what cannot run: a tick outside the run,
        a failure of a module the robot does not have then, a change that cannot be made."""
        n_ticks = require_count("n_ticks", spec["n_ticks"], MAX_TICKS + 1)
        changes = [Change(**c) for c in spec.get("morphosis", [])]
        for change in changes:
            if not (count(change.tick) and 1 <= change.tick < n_ticks):
                raise ValueError(f"morphosis: the {change.kind} of {change.module} at tick {change.tick!r} is not "
                                 f"in ticks 1 to {n_ticks - 1}")
        # In the order they are made; those of one tick in the file's order (a module can attach to
        # one that attaches before it).
        changes.sort(key=lambda change: change.tick)
        if repeat := first_repeat(changes):
            first, second = repeat
            raise ValueError(f"morphosis: the {first.kind} and the {second.kind} of {first.module} are both at tick "
                             f"{first.tick}; give them ticks of different iterations")
        shapes = list(zip(changes, morphologies(morphology, changes)))
        failures = []
        for entry in spec.get("failures", []):
            if not (isinstance(entry, dict) and isinstance(entry.get("module"), str) and "tick" in entry):
                raise ValueError(f"failures: each must be an object with a module and a tick, got {entry!r}")
            if not (count(entry["tick"]) and entry["tick"] < n_ticks):
                raise ValueError(f"failures: {entry['module']} at tick {entry['tick']!r} is not in ticks 0 to "
                                 f"{n_ticks - 1}")
            failures.append((entry["tick"], entry["module"]))
        failures.sort()
        for tick, module in failures:
            robot_then = ([morphology] + [shape for change, shape in shapes if change.tick <= tick])[-1]
            if module not in robot_then.module_ids:
                raise ValueError(f"failures: {module} at tick {tick}: the robot has no such module then")
        return cls(n_ticks, failures, by_tick(shapes))


def served_settings(spec: dict, n_ticks: int) -> bytes:
    """The Settings message a --run-config's "serve" makes (what the modules and the broadcaster
    are told); ValueError if it cannot be one, or is of another length of run than the world's."""
    served = spec["serve"]
    if not (isinstance(served, dict) and served.get("n_ticks") == n_ticks):
        raise ValueError(f"serve must be an object whose n_ticks is the run's {n_ticks}")
    return Settings(json.dumps(served)).encode()


class WorldProcess:
    def __init__(self, args: argparse.Namespace, session: zenoh.Session, served: bytes, world: World,
                 schedule: Schedule):
        """served: the settings message to answer (served_settings); world and schedule: the
        run's robot, world and timetable, read by main from the --run-config."""
        self.args, self.session, self.robot = args, session, args.robot
        self.world, self.morphology, self.config = world, world.morphology, world.config
        self.n_ticks, self.failures, self.changes = schedule.n_ticks, schedule.failures, schedule.changes
        self.modules = self.morphology.module_ids
        self.inbox = Inbox()
        self.inbox.subscribe(session, keys.all_setpoints(self.robot))
        self.inbox.subscribe(session, keys.all_halts(self.robot))
        self.inbox.subscribe(session, keys.control_key(self.robot))
        self.inbox.subscribe_liveliness(session, keys.liveliness_prefix(self.robot, "module"))
        self.attendance = Attendance()
        """The latest set-points, and the modules whose process died or stopped answering
        (their joints are locked where they were)."""
        self.scheduled: set[str] = set()
        """Modules failed by the run's --fail schedule (locked at their initial angles)."""
        self.handshaken: set[str] = set()
        """Modules this world has told who is plugged into them. Only these count as up: a module
        process left running by an earlier run's world (its launcher killed) has a token too."""
        self.queryables = [
            session.declare_queryable(keys.settings_key(self.robot),
                                      lambda q: q.reply(keys.settings_key(self.robot), served)),
            session.declare_queryable(keys.all_neighbours(self.robot), self._answer_neighbours),
        ]
        self.pub_tick = Sender(session, keys.tick_key(self.robot))
        self.pub_pose = Sender(session, keys.pose_key(self.robot))
        self.pub_event = Sender(session, keys.event_key(self.robot))
        self.stopped = False
        self.halted_by: str | None = None
        """The first module that said the run cannot go on (a Halt): no tick follows, and no
        module is locked, until the launcher's stop."""
        self.released = -1
        """The latest tick published to the modules (-1: none yet)."""
        self.released_at_s = np.zeros(self.n_ticks + 1)
        """When each tick was published (s, monotonic clock)."""
        self.token = session.liveliness().declare_token(keys.liveliness_key(self.robot, "world", "world"))

    def _answer_neighbours(self, query: zenoh.Query) -> None:
        """The connector handshake: who is plugged into each connector of the asking module; no
        answer for one the run attaches later, a Refusal for one the robot does not have (or no
        longer has) and no --attach brings."""
        try:
            module_id = keys.parse_key(str(query.key_expr)).module
        except ValueError:
            return
        morphology = self.world.morphology  # swapped whole on a change, so consistent here
        if module_id in morphology.module_ids:
            key = keys.neighbours_key(self.robot, module_id)
            query.reply(key, Neighbours(module_id, morphology.connectors_of(module_id)).encode())
            self.handshaken.add(module_id)
        elif not any(change.kind == "attach" and change.module == module_id
                     for changes in self.changes.values() for change, _ in changes):
            ids = sorted(morphology.module_ids)
            listed = ", ".join(ids[:MODULES_LISTED]) + (f", … ({len(ids)} in all)" if len(ids) > MODULES_LISTED else "")
            query.reply_err(Refusal(f"the robot has no module {module_id} (modules: {listed})").encode())

    def _changes(self, tick: int) -> None:
        """Attach and detach modules at ``tick`` (between the physics and the release of the tick)."""
        for change, shape in self.changes[tick]:
            self._change(change, shape)

    def _change(self, change: Change, shape: Morphology) -> None:
        """One attachment or detachment: the world, then every module whose links it changes."""
        before = self.world.morphology.neighbours()
        if change.kind == "attach":
            self.world.attach(shape, change.module)
            self.attendance.expect(change.module, change.tick)
        else:
            self.world.detach(shape, change.module)
            self.attendance.forget(change.module)
            self.scheduled.discard(change.module)  # plugged in again later, it is a fresh module
            self.handshaken.discard(change.module)
            self._tell_neighbours(change.module, {}, attached=False)
        self.modules = shape.module_ids
        after = shape.neighbours()
        for module_id in sorted(m for m in self.modules if m != change.module and before.get(m) != after[m]):
            self._tell_neighbours(module_id, shape.connectors_of(module_id))
        self._event(change.event, **change_event(change, shape))
        log.info("%s %sed at tick %d", change.module, change.kind, change.tick)
        if change.kind == "attach":
            self._wait_for_module(change.module)

    def _tell_neighbours(self, module_id: str, connectors: dict[str, str], attached: bool = True) -> None:
        """Tell a module its neighbours and wait for its acknowledgement, so that it has them
        before the next tick (a put could overtake or be overtaken by the tick)."""
        key = keys.rewire_key(self.robot, module_id)
        for reply in self.session.get(key, payload=Neighbours(module_id, connectors, attached).encode(),
                                      timeout=self.args.deadline):
            if reply.ok is not None:
                return
        log.warning("%s did not acknowledge its new neighbours within %.1f s", module_id, self.args.deadline)

    def _wait_for_module(self, module_id: str) -> None:
        """Wait for an attached module's process (the launcher starts it on the event); one
        that does not come up in time is treated as lost until it sends set-points."""
        deadline = time.monotonic() + self.args.startup_timeout
        while module_id not in self._modules_up():
            if self.stopped or self.halted_by is not None:
                return
            if time.monotonic() > deadline:
                self._fail(module_id, "module_lost")
                return
            self._pump(0.05)

    def _pump(self, timeout_s: float) -> None:
        item = self.inbox.get(timeout_s)
        while item is not None:
            key, payload = item
            try:
                kind = keys.parse_key(key).kind
                if kind == "control":
                    self.stopped = is_stop(payload)
                elif kind == "halt":
                    halt = Halt.decode(payload)
                    if keys.halt_key(self.robot, halt.module) != key or halt.module not in self.modules:
                        raise MessageError(f"halt of {halt.module!r} on {key}")
                    if halt.tick > self.released:  # another run's module, of a later tick
                        raise MessageError(f"halt of {halt.module} at tick {halt.tick}, which is not released yet "
                                           f"(tick {self.released} is)")
                    if self.halted_by is None:
                        log.info("module %s says the run cannot go on at tick %d; waiting for the launcher's stop",
                                 halt.module, halt.tick)
                        self.halted_by = halt.module
                elif kind == "alive":
                    module_id = keys.parse_key(key).ident
                    # After the stop, modules end on their own: that is no loss. Before the
                    # first tick, one that ends (restarted by hand) is only not up again yet.
                    # After a halt the run is over: one that ends then is no loss either.
                    if (payload == GONE and module_id in self.modules and not self.stopped and self.released >= 0
                            and self.halted_by is None):
                        self._fail(module_id, "module_lost")
                else:
                    message = SetPoints.decode(payload)
                    if keys.setpoints_key(self.robot, message.module) != key or message.module not in self.modules:
                        raise MessageError(f"set-points for {message.module!r} on {key}")
                    if message.tick > self.released:  # it would count as on time for ever after
                        raise MessageError(f"set-points of {message.module} for tick {message.tick}, which is not "
                                           f"released yet (tick {self.released} is)")
                    self.attendance.receive(message)
            except (MessageError, ValueError) as err:
                self.inbox.drop(key, err)
            item = self.inbox.get(0.0)

    def _fail(self, module_id: str, event: str) -> None:
        """A module that died or hangs: lock its joints where they are and stop waiting for it."""
        if not self.attendance.fail(module_id):
            return
        if module_id in self.scheduled:  # failed already (--fail): it stays at its initial angles
            where = {"locked_at": "initial"}
        else:
            angles = self.world.joint_angles(module_id)
            self.world.lock_module(module_id, angles)
            where = {"locked_at": "current", "angles_rad": [float(a) for a in angles]}
        log.warning("%s: %s; joints locked", module_id, event.replace("_", " "))
        self._event(event, module=module_id, **where)

    def _rejoin(self, tick: int) -> None:
        """Failed modules whose set-points are current again take part once more."""
        for module_id in self.attendance.rejoining(tick):
            if module_id not in self.scheduled:
                self.world.unlock_module(module_id)
            log.info("%s rejoined", module_id)
            self._event("module_rejoined", module=module_id)

    def _modules_up(self) -> set[str]:
        """The modules whose process is up and has had its neighbours from this world."""
        return alive(self.session, self.robot, "module") & self.handshaken

    def wait_for_processes(self) -> None:
        deadline = time.monotonic() + self.args.startup_timeout
        while True:
            missing = set(self.modules) - self._modules_up()
            if not alive(self.session, self.robot, "reward"):
                missing.add("reward broadcaster")
            if not missing:
                return
            if time.monotonic() > deadline:
                # A world started by hand again after its run's launcher gave the run up waits for
                # processes that are gone with it.
                gone = "" if wait_until_read(self.session, self.robot, LAUNCHER_PROBE_S) else (
                    f" (no launcher of the robot {self.robot!r} answers: has its run ended?)")
                raise TimeoutError(f"not up after {self.args.startup_timeout} s: {', '.join(sorted(missing))}{gone}")
            if self.stopped:
                raise Stop("stop command")
            self._pump(0.2)

    def _event(self, event: str, **fields) -> None:
        self.pub_event.put(Event(self.world.sim_time_s, event, json.dumps(fields, sort_keys=True)).encode())

    def _apply(self, tick: int, require_all: bool) -> None:
        if require_all:
            waited_s = 0.0
            while not self.stopped and self.halted_by is None and self.attendance.late(self.modules, tick):
                if waited_s > self.args.deadline:
                    self._pump(0.0)  # what came in the step that went past the deadline is on time
                    if self.halted_by is None:
                        for module_id in self.attendance.late(self.modules, tick):
                            self._fail(module_id, "module_unresponsive")
                    break
                before = time.monotonic()
                self._pump(LOCKSTEP_WAIT_STEP_S)
                # A step that took much longer was this process not running (stopped, or not
                # scheduled on a loaded host): the modules were not late by that time, and what
                # they sent meanwhile is read in the next step, before anyone is found late.
                waited_s += min(time.monotonic() - before, LONGEST_WAIT_STEP_S)
            if self.attendance.all_failed(self.modules):
                # Nobody to wait for: the inbox is still read, at up to 100 ticks a second, so a
                # module that comes back can catch up and rejoin, and a stop is heard.
                self._pump(0.01)
        else:
            # What came meanwhile is read first: a world running behind the wall clock skips its
            # wait for the tick's time, where the inbox is read. Counted from a tick's release,
            # not from a module's last message: after a stall of the world itself, the modules,
            # which had answered every tick, are not overdue.
            self._pump(0.0)
            if self.halted_by is None:
                for module_id in self.attendance.overdue(self.modules, self.released_at_s, self.released,
                                                         time.monotonic(), self.args.deadline):
                    self._fail(module_id, "module_unresponsive")
        self._rejoin(tick)
        for module_id, angles_rad in self.attendance.targets().items():
            self.world.set_targets(module_id, angles_rad)

    def run(self) -> None:
        """Tick k+1 is released as soon as the set-points of tick k are in (realtime: when its
        time on the wall clock comes), and the physics of tick k runs while the modules compute
        (their set-points never depend on it)."""
        lockstep = self.args.sync == "lockstep"
        started = time.monotonic()
        tick_wall_s = np.zeros(self.n_ticks)
        previous = time.perf_counter()
        dt = self.config.control_period_s
        self._release(0)
        self.pub_pose.put(Pose(0, 0.0, self.world.com_xy()).encode())
        for tick in range(self.n_ticks):
            if self.stopped:
                return
            for at_tick, module_id in self.failures:
                if at_tick == tick:
                    self.scheduled.add(module_id)
                    self.world.lock_module(module_id)
                    self._event("module_failed", module=module_id, locked_at="initial")
            if lockstep:
                self._apply(tick, require_all=True)
            else:
                wake = started + (tick + 1) * dt
                while time.monotonic() < wake:
                    self._pump(max(0.0, min(0.005, wake - time.monotonic())))
                self._apply(tick, require_all=False)
            if self.halted_by is not None:
                self._wait_for_stop()
                return
            if tick + 1 in self.changes:  # the change needs the physics done: no pipelining this tick
                self._step_physics()
                changing = time.monotonic()
                self._changes(tick + 1)
                if self.halted_by is not None:  # heard while it waited for an attached module
                    self._wait_for_stop()
                    return
                # Realtime: the schedule goes on from the end of the change (an attachment waits
                # for its module's process) rather than racing through the ticks it fell behind.
                started += time.monotonic() - changing
                self._release(tick + 1)
            else:
                self._release(tick + 1)
                self._step_physics()
            now = time.perf_counter()
            tick_wall_s[tick] = now - previous
            previous = now
        self._event("timing", **tick_timing(tick_wall_s), world_dropped_messages=self.inbox.dropped)

    def _wait_for_stop(self) -> None:
        """After a module's Halt: read the inbox until the launcher's stop; TimeoutError after
        HALT_WAIT_S without one (exit 1: no launcher took the Halt)."""
        deadline = time.monotonic() + HALT_WAIT_S
        while not self.stopped:
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no stop came within {HALT_WAIT_S:g} s of module {self.halted_by}'s halt")
            self._pump(0.1)

    def _release(self, tick: int) -> None:
        """Publish ``tick``: the modules may now compute its set-points."""
        self.released = tick
        self.released_at_s[tick] = time.monotonic()
        self.pub_tick.put(Tick(tick, tick * self.config.control_period_s).encode())

    def _step_physics(self) -> None:
        """One control period of physics, then the centre of mass to the broadcaster."""
        self.world.step()
        self.pub_pose.put(Pose(self.world.tick, self.world.sim_time_s, self.world.com_xy()).encode())
        posture = self.world.posture_change()
        if posture is not None:
            self._event(posture[0], **posture[1])

    def wait_for_modules_to_leave(self, timeout_s: float = 10.0) -> None:
        """Serve the robot's modules (in peer mode they reach the others through this process)
        until each has ended, at most timeout_s; a module detached before the end has no more
        to say, and one that hung there would have held the end for all of timeout_s."""
        deadline = time.monotonic() + timeout_s
        robot = set(self.world.module_ids)
        while time.monotonic() < deadline and alive(self.session, self.robot, "module") & robot:
            time.sleep(0.1)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging("world", "", args.verbose)
    exit_with_parent()  # before the model's build and settle, which can take minutes
    try:
        with stop_raised_on_signals():
            spec = json.loads(args.run_config.read_text())
            missing = missing_keys(spec, WORLD_SPEC_KEYS)
            if missing:
                raise ValueError(f"not a world.json (the run directory's DIR/world.json): no {', '.join(missing)}")
            morphology = morphology_from(spec["morphology"], str(args.run_config))
            schedule = Schedule.of(spec, morphology)
            served = served_settings(spec, schedule.n_ticks)
            world = World(morphology, WorldConfig.from_dict(spec["world"]))
            for _, shape in (entry for entries in schedule.changes.values() for entry in entries):
                world.terrain_reach(shape)  # the robot a morphosis makes stays on the height field too
    except Stop as sig:
        log.info("stopping on %s", sig)
        return stopped_exit_code()
    except RecursionError:
        print(f"error: {args.run_config}: nested too deeply", file=sys.stderr)
        return 2
    except (OSError, ValueError, KeyError, TypeError, MorphologyError) as err:
        problem = f"no {err}" if isinstance(err, KeyError) else err
        print(f"error: {args.run_config}: {problem}", file=sys.stderr)
        return 2

    def body(session: zenoh.Session) -> None:
        process = WorldProcess(args, session, served, world, schedule)
        process.wait_for_processes()
        log.info("all processes up; running %d ticks (%s)", process.n_ticks, args.sync)
        process.run()
        process.wait_for_modules_to_leave()

    return run_process(args, body)


if __name__ == "__main__":
    sys.exit(main())
