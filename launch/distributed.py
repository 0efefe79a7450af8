"""The Zenoh engine: one process per module, a world process and a reward broadcaster.

The launcher starts them on loopback with explicit endpoints (multicast scouting off),
records what they report into the run directory, and always stops every child: on
completion, on Ctrl-C or SIGTERM, and, through the children's parent-death signal, even
when the launcher itself is killed.
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import json
import logging
import os
import re
import secrets
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from bus import keys
from bus.runtime import EXIT_UNUSABLE, Inbox, Unusable, query, serve_receipts, wait_until_read
from bus.schema import (MAX_REASON_CHARS, STOP, UNREPORTED, Control, Event, Halt, MessageError, Reward, Settings,
                        Status)
from bus.session import (CONNECT_FAILURE, free_tcp_port, host_and_port, loopback_endpoint, open_retrying, zenoh_config,
                         zenoh_error_text)
from bus.validate import finite_number
from launch.cli import BY_HAND_COMMANDS, EngineError, stop_signals_ignored
from launch.config import RunConfig, completed_iteration
from launch.recorder import RunRecorder, signals_deferred
from launch.secure import write_secure_configs
from world_sim.morphology import Morphology

log = logging.getLogger(__name__)
STOP_GRACE_S = 3.0
# How often (wall seconds) the supervisor looks at its children, and how long the world or
# the router may be gone before an unfinished run is given up.
CHECK_INTERVAL_S = 0.2
GONE_GRACE_S = 2.0
EXTERNAL_START_S = 600.0
"""Wall seconds to wait for processes started by hand (--external-world, --external-modules)."""
OWN_EXIT_WAIT_S = 10.0
"""Wall seconds, all together, that the children of a complete run get to end on their own."""
MAX_RESTARTS = 5
"""With --restart-failed, restarts of one process before the run is given up (one that cannot run)."""


def world_spec(config: RunConfig, morphology: Morphology, run_id: str | None = None) -> dict:
    """The world's run config (DIR/world.json): everything the world process needs (the
    robot as its document, so a world on another host needs no morphology file), and the
    settings it serves to the modules and the broadcaster. ``run_id`` (served as ``run``):
    what tells a module a world of its own run from the next run's (see new_run_id)."""
    return {
        "morphology": morphology.to_dict(),
        "world": config.to_dict()["world"],
        "n_ticks": config.n_ticks,
        "failures": [{"module": f.module, "tick": config.failure_tick(f)} for f in config.failures],
        "morphosis": [dataclasses.asdict(change) for change, _ in config.changes(morphology)],
        "serve": {
            "controller": config.controller_settings().to_dict(),
            "reward": config.to_dict()["reward"],
            "n_ticks": config.n_ticks,
            "run": run_id,
        },
    }


def new_run_id() -> str:
    """A run's identity for world_spec: random, so that no two runs share one. A module left
    running by a killed launcher knows the next run's world by it when that world comes up."""
    return secrets.token_hex(8)


LOG_RECORD = re.compile(r"\d{4}-\d\d-\d\d [\d:,]+ (?P<level>[A-Z]+) \S+ \S+: (?P<message>.*)")
"""A line of a process's log as bus.runtime's logging writes it."""


def last_error(log_file: Path, tail_bytes: int = 8192) -> str | None:
    """The last error a process wrote to its log: its last line that is neither blank nor an
    INFO, WARNING or DEBUG record (an ERROR record's message, or a traceback's last line:
    the exception); None if there is none, or no log."""
    try:
        with open(log_file, "rb") as stream:
            stream.seek(max(0, stream.seek(0, os.SEEK_END) - tail_bytes))
            lines = stream.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        record = LOG_RECORD.fullmatch(line.strip())
        if record is not None and record["level"] in ("INFO", "WARNING", "DEBUG"):
            continue
        if line.strip():
            return (record["message"] if record is not None else line.strip())[:300]
    return None


def exited(what: str, code: int, log_file: Path, when: str = "") -> str:
    """'WHAT exited with code N WHEN (its last error); see LOG'. A signal's exit (code < 0)
    left no error of its own: the signal is named instead."""
    why = last_error(log_file) if code > 0 else signal_name(-code) if code < 0 else None
    return f"{what} exited with code {code}{when}{f' ({why})' if why else ''}; see {log_file}"


def signal_name(number: int) -> str:
    """SIGKILL for 9; 'signal N' for one this system has no name for."""
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def module_of(process: str) -> str | None:
    """The module a process of Children runs ("module-ID"), or None (the world, the
    broadcaster, the router): a module may be named "world" too."""
    return process.removeprefix("module-") if process.startswith("module-") else None


@dataclass
class Children:
    """The processes the launcher started, stopped together, the world first (see stop)."""

    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    argv: dict[str, list[str]] = field(default_factory=dict)
    checkpoints: dict[str, Path] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)
    superseded: list[tuple[str, subprocess.Popen]] = field(default_factory=list)
    """Processes still running when their name was started again (a module detached and
    attached again before its first process had ended), with that name: stopped with the others."""

    def start(self, name: str, argv: list[str], log_dir: Path, checkpoint: Path | None = None) -> None:
        """Start ``python -m argv``; checkpoint: the file it resumes from (--resume) when restarted."""
        self.argv[name] = argv
        self.restarts.pop(name, None)  # a module attached again is a new one: MAX_RESTARTS of its own
        if checkpoint is not None:
            self.checkpoints[name] = checkpoint
        self._spawn(name, argv, log_dir)

    def restart(self, name: str, log_dir: Path) -> None:
        """Start a process again as it was last started, resuming from its checkpoint if it
        has written one."""
        checkpoint = self.checkpoints.get(name)
        resume = ["--resume"] if checkpoint is not None and checkpoint.exists() else []
        self.restarts[name] = self.restarts.get(name, 0) + 1
        self._spawn(name, self.argv[name] + resume, log_dir)

    def _spawn(self, name: str, argv: list[str], log_dir: Path) -> None:
        env = {**os.environ, "ROOMBOTS_LAUNCHER_PID": str(os.getpid()), "PYTHONUNBUFFERED": "1"}
        if name in self.procs and self.procs[name].poll() is None:
            self.superseded.append((name, self.procs[name]))
        with open(log_dir / f"{name}.log", "a") as stream:
            self.procs[name] = subprocess.Popen([sys.executable, "-m", *argv], stdout=stream,
                                                stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def exited_early(self) -> list[str]:
        """Processes that ended with an error (or a signal) before being told to stop."""
        return [name for name, p in self.procs.items() if p.poll() not in (None, 0)]

    def running_modules(self) -> set[str]:
        return {module for name, p in self.procs.items() if (module := module_of(name)) is not None and p.poll() is None}

    def stop(self) -> None:
        """Stop every process still running: the world first, then the others. Each gets
        SIGTERM, and SIGKILL if still running STOP_GRACE_S later (a hung or stopped process,
        or one whose last messages wait on a router that is gone), with one warning that
        names them. The world goes first because it records a module whose process ends as
        lost: the stop sent over a router could reach it after the modules' ends."""
        every = [*self.procs.items(), *self.superseded]
        killed = [*_stop_together([(name, p) for name, p in every if name == "world"]),
                  *_stop_together([(name, p) for name, p in every if name != "world"])]
        if killed:  # one line: all of them, where they wait on a router that is gone
            log.warning("%s did not end within %g s of the stop: killed", ", ".join(dict.fromkeys(killed)), STOP_GRACE_S)


def _stop_together(procs: list[tuple[str, subprocess.Popen]]) -> list[str]:
    """SIGTERM to each of ``procs`` still running, SIGKILL to any still running STOP_GRACE_S
    later; the names of those killed."""
    for _, p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    killed = []
    for name, p in procs:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            killed.append(name)
    return killed


def _wait_for_port(port: int, name: str, proc: subprocess.Popen | None, log_dir: Path, timeout_s: float = 30.0) -> None:
    """Wait until the world or the router (``name``: ``proc``, or one started by hand when
    None) listens on ``port``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise EngineError(exited(f"the {name} process", proc.returncode, log_dir / f"{name}.log",
                                     " during start-up"))
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise EngineError(f"the {name} did not listen on port {port} within {timeout_s} s")


HALT_GRACE_S = 1.0
"""After a module's Halt, how long the launcher waits for the other modules' of that tick (wall
s), to name the one the in-process engine would."""
LATE_REPORT_S = 10.0
"""Wall seconds an iteration's θ rows wait for a module that has not reported it: longer than
any live module's report lags behind the others', so only a dead or hung module's is given up on."""
FINAL_REPORT_WAIT_S = 10.0
"""Wall seconds after the world's end that the launcher waits for the modules' final reports
and the last reward before it closes the run without them."""


TIMING_FIELDS = ("tick_p50_ms", "tick_p99_ms", "ticking_wall_s", "world_dropped_messages")
"""The fields of the world's timing event (world_sim.world.tick_timing and its dropped count),
the only ones it may add to summary.json."""


REPORTS_REMEMBERED = 16
"""Reports per module whose content the launcher keeps, to tell a copy from a second process's:
a copy or a restarted module's report comes within a window or two of the first."""


class Collector:
    """Turns the processes' reports into rows of the run's files.

    The θ rows of an iteration are written in iteration order, once every module of the robot
    at that iteration (the run's attachments and detachments applied) has reported it. Reports
    arrive in any order, and a live module's may lag the others' by several iterations, so an
    incomplete iteration is written only when it has waited LATE_REPORT_S (its module is dead,
    or hung through it) or at the end. A report for an iteration written already (its module
    was given up on, then spoke again) is written at once, so it holds up no later iteration.
    """

    def __init__(self, config: RunConfig, morphology: Morphology, recorder: RunRecorder, progress,
                 clock=time.monotonic):
        self.config, self.recorder, self.progress, self.clock = config, recorder, progress, clock
        self.ordered_shapes = [(tuple(morphology.module_ids), 0)] + [
            (tuple(shape.module_ids), change.tick) for change, shape in config.changes(morphology)]
        """(the robot's modules in the in-process engine's order, the tick they count from)."""
        self.shapes = [(frozenset(modules), since) for modules, since in self.ordered_shapes]
        self.changing = frozenset(change.module for change, _ in config.changes(morphology))
        """The modules the run attaches or detaches."""
        self.every_module = frozenset().union(*(modules for modules, _ in self.shapes))
        """The modules the robot has at some tick: the only ones a module event may name."""
        self.attached: list[str] = []
        """Modules attached whose process the launcher has still to start."""
        self.detached: set[str] = set()
        """Modules detached so far: a process of theirs that dies is not brought back."""
        self.kinds: dict[int, str] = {}
        self.rewards: list[Reward] = []
        self.last_reward_window: int | None = None
        self.broadcaster_dropped = 0
        """The dropped count of the latest reward: the broadcaster's, since it last started."""
        self.estimates: dict[tuple[int, int], dict[str, tuple[float, ...]]] = {}
        self.first_reported_at: dict[tuple[int, int], float] = {}
        self.written_through: tuple[int, int] = (-1, -1)
        """The last (tick, iteration) report whose θ rows are written."""
        self.final: dict[str, Status] = {}
        self.module_dropped: dict[str, int] = {}
        """The dropped count of each module's latest status: its process's, since it last started."""
        self.module_unrewarded: dict[str, int] = {}
        """Likewise its count of windows run whole whose reward came too late for their update."""
        self.reported: dict[str, dict[tuple[int, bool], tuple]] = {}
        """module -> (window, final) -> what its latest REPORTS_REMEMBERED reports said: a second
        report of a window must say the same."""
        self.reported_before_restart: dict[str, int] = {}
        """module -> the last window its process had reported when the launcher restarted it."""
        self.rejoin_awaited: set[str] = set()
        """Modules restarted whose new process has not rejoined the world yet: one still out at
        the world's end (restarted near it) has run no window, so it sends no final report."""
        self.latest_iteration: dict[str, tuple[int, int]] = {}
        """module -> (window, learner iteration) of its report of the latest window that starts
        an iteration, where it checkpoints first: a process restarted without its checkpoint
        reports a lower iteration at a later one. (Random search and frozen learners count
        every window, so a resumed process may well report less within an iteration.)"""
        self.learning_lost: dict[str, int] = {}
        """module -> how often its learner went back to an earlier iteration (a process started
        again without --resume, or without a checkpoint to resume)."""
        self.finished_at: float | None = None
        """Wall time at which the world reported the end of the run."""
        self.halts: dict[str, Halt] = {}
        """module -> the Halt it sent: the run cannot go on."""
        self.first_halt_at: float | None = None
        """Wall time of the first Halt."""

    def on_halt(self, halt: Halt) -> None:
        """A module says the run cannot go on (its oscillators diverged, its learner failed)."""
        if halt.module not in self.every_module:
            raise MessageError(f"halt of {halt.module!r}, which the robot never has")
        self.halts.setdefault(halt.module, halt)
        if self.first_halt_at is None:
            self.first_halt_at = self.clock()

    def halted(self) -> str | None:
        """Why the run cannot go on, once a module has said so: the reason of the Halt the
        in-process engine would have stopped at (the earliest tick, then the first module in its
        order), when every module of that tick has halted or HALT_GRACE_S has passed since the
        first Halt; None before."""
        if self.first_halt_at is None:
            return None
        tick = min(halt.tick for halt in self.halts.values())
        order = next(modules for modules, since in reversed(self.ordered_shapes) if since <= tick)
        if not (set(order) <= self.halts.keys() or self.clock() >= self.first_halt_at + HALT_GRACE_S):
            return None
        first = min((h for h in self.halts.values() if h.tick == tick),
                    key=lambda h: order.index(h.module) if h.module in order else len(order))
        return first.reason

    def modules_at(self, tick: int) -> frozenset[str]:
        """The robot's modules at a control tick (a change at a tick counts from that tick on)."""
        return next(modules for modules, since in reversed(self.shapes) if since <= tick)

    def on_event(self, event: Event) -> None:
        """Record a world event; MessageError for fields this launcher cannot record or act on
        (a world of someone else's making, or a stranger's, may send anything)."""
        fields = json.loads(event.fields_json)
        if reserved := sorted({"t_s", "event"} & fields.keys()):
            raise MessageError(f"event {event.event} has fields named {', '.join(reserved)}, which events.jsonl keeps "
                               "for the time and the event's name")
        if event.event == "timing":
            if unknown := sorted(k for k, v in fields.items() if k not in TIMING_FIELDS or not finite_number(v)):
                raise MessageError(f"timing event with unknown or non-numeric fields: {', '.join(unknown)}")
            self.recorder.ticks_timed(fields)
            self.finished_at = self.clock()
            return
        module = fields.get("module")
        if event.event.startswith("module_") and not (isinstance(module, str) and module in self.every_module):
            raise MessageError(f"{event.event} of {module!r}, which is no module of this run")
        if event.event in ("module_attached", "module_detached") and module not in self.changing:
            raise MessageError(f"{event.event} of {module!r}, which this run neither attaches nor detaches")
        if event.event == "module_attached":
            self.attached.append(module)
            self.detached.discard(module)
        elif event.event == "module_detached":
            self.detached.add(module)
            self.latest_iteration.pop(module, None)  # plugged in again, it is a fresh module
        elif event.event == "module_rejoined":
            self.rejoin_awaited.discard(module)
        self.recorder.event(event.sim_time_s, event.event, **fields)

    def on_status(self, status: Status) -> None:
        """A module's report; MessageError for a window the run does not have, or a second
        report of a window unlike the first (two processes of one module); a copy is ignored."""
        if not status.final and status.window >= self.config.n_windows:
            raise MessageError(f"status of {status.module} for window {status.window}; the run has "
                               f"{self.config.n_windows}")
        tick = self.config.n_ticks if status.final else status.window * self.config.ticks_per_window
        if status.module not in self.modules_at(tick):
            return
        said = (status.kind, status.iteration, status.theta, status.theta_run)
        reported = self.reported.setdefault(status.module, {})
        first = reported.setdefault((status.window, status.final), said)
        if status.window > self.reported_before_restart.get(status.module, -1):
            self.rejoin_awaited.discard(status.module)  # it runs again (restarted before tick 0: no rejoin event)
        if first is not said:  # a report again: a copy on the way, or a restarted module's
            # A restarted module resumes from its checkpoint and may miss rewards its former
            # process had learnt from: its reports of those windows may differ; the first stand.
            if first != said and status.window > self.reported_before_restart.get(status.module, -1):
                raise MessageError(f"a second report of {status.module}'s window {status.window}, unlike the first: "
                                   f"do two processes run {status.module}? (start each module once)")
            return
        if len(reported) > REPORTS_REMEMBERED:  # a run's worth would grow without bound
            del reported[min(reported)]
        latest_window, latest = self.latest_iteration.get(status.module, (-1, 0))
        # status.window > latest_window: not a report that was overtaken on the way.
        if (status.final or completed_iteration(status.window) is not None) and status.window > latest_window:
            if status.iteration < latest:
                self.learning_lost[status.module] = self.learning_lost.get(status.module, 0) + 1
                log.warning("%s reports learner iteration %d after %d: its process started again without its "
                            "learning (restart a module with --resume to continue from its checkpoint)",
                            status.module, status.iteration, latest)
            self.latest_iteration[status.module] = (status.window, status.iteration)
        self.module_dropped[status.module] = status.dropped
        self.module_unrewarded[status.module] = status.unrewarded
        if status.final:
            self.final[status.module] = status
            report = (tick, self.config.final_iteration)
        elif (iteration := completed_iteration(status.window)) is not None:
            report = (tick, iteration)
        else:
            report = None
        if not status.final:
            self.kinds.setdefault(status.window, status.kind)
        if report is not None and report <= self.written_through:
            self.recorder.theta(report[1], tick * self.config.control_period_s, {status.module: status.theta})
        elif report is not None:
            self.estimates.setdefault(report, {})[status.module] = status.theta
            self.first_reported_at.setdefault(report, self.clock())
            self.flush_estimates()
        self._flush_rewards()

    def restarted(self, module: str) -> None:
        """The launcher restarted the module's process (see on_status and rejoin_awaited)."""
        self.reported_before_restart[module] = max((window for window, _ in self.reported.get(module, ())), default=-1)
        self.rejoin_awaited.add(module)

    def flush_estimates(self, everything: bool = False) -> None:
        """Write the θ rows of the (tick, iteration) reports that are ready, in order (see the class)."""
        now = self.clock()
        for report in sorted(self.estimates):
            complete = len(self.estimates[report]) >= len(self.modules_at(report[0]))
            if not (everything or complete or now - self.first_reported_at[report] > LATE_REPORT_S):
                return
            tick, iteration = report
            with signals_deferred():  # taken from the reports only once written
                self.recorder.theta(iteration, tick * self.config.control_period_s, self.estimates.pop(report))
                del self.first_reported_at[report]
                self.written_through = report

    def on_reward(self, reward: Reward) -> None:
        """A window's reward; MessageError for a window the run does not have, or one at or
        before the last one taken (a copy, or out of order: rewards.csv has each once, in order)."""
        if reward.window >= self.config.n_windows:
            raise MessageError(f"reward of window {reward.window}; the run has {self.config.n_windows}")
        if self.last_reward_window is not None and reward.window <= self.last_reward_window:
            raise MessageError(f"reward of window {reward.window} after that of window {self.last_reward_window}")
        self.last_reward_window = reward.window
        self.rewards.append(reward)
        self.broadcaster_dropped = reward.dropped
        self._flush_rewards()

    def _flush_rewards(self, everything: bool = False) -> None:
        """Write the rewards in window order, each with the kind its window's first status
        report named. A window that no module reported (every one dead or hung through it) is
        written as UNREPORTED once a later window's kind is in, or at the end (``everything``),
        so that it holds up no later reward and none is lost."""
        while self.rewards:
            window = self.rewards[0].window
            if not (window in self.kinds or everything or any(later > window for later in self.kinds)):
                return
            with signals_deferred():  # taken from the reports only once written
                kind = self.kinds.pop(window) if window in self.kinds else UNREPORTED
                reward = self.rewards.pop(0)
                self.recorder.reward(reward.window, reward.t_end_s, reward.reward_m_s, kind)
            if self.progress:
                self.progress(self.recorder)

    def done(self, running_modules: set[str]) -> bool:
        """The world has finished, every module still running has sent its final report and
        the last window's reward is in (a hung module or a lost reward is given FINAL_REPORT_WAIT_S). The
        modules send their final report once they have the last reward, but the launcher's
        copy of that reward comes from another process and may arrive after it."""
        if self.finished_at is None:
            return False
        # Rewards come in window order (on_reward refuses one out of it): once the last window's
        # is in, a window still missing was lost for good (the broadcaster restarted meanwhile).
        last_reward_in = self.last_reward_window == self.config.n_windows - 1
        return ((not self.unfinished(running_modules) and last_reward_in)
                or self.clock() - self.finished_at > FINAL_REPORT_WAIT_S)

    def unfinished(self, running_modules: set[str]) -> set[str]:
        """The running modules of the robot at its end whose final report is not in (one
        detached before the end sends none, nor one restarted that has not rejoined)."""
        return (running_modules & self.modules_at(self.config.n_ticks)) - set(self.final) - self.rejoin_awaited

    def close(self) -> None:
        self.flush_estimates(everything=True)
        self._flush_rewards(everything=True)
        self.recorder.extra_summary["module_dropped_messages"] = dict(sorted(self.module_dropped.items()))
        self.recorder.extra_summary["module_missed_rewards"] = dict(sorted(self.module_unrewarded.items()))
        self.recorder.extra_summary["broadcaster_dropped_messages"] = self.broadcaster_dropped
        self.recorder.extra_summary["module_learning_lost"] = dict(sorted(self.learning_lost.items()))


@dataclass(frozen=True)
class DistributedOptions:
    """How the Zenoh engine runs. sync: "lockstep" or "realtime". trace: record every message
    to DIR/trace.mcap. robot_name: the key prefix. restart_failed: restart processes that die.
    port: loopback port the world (under --secure, the router) listens on (default: a free
    one). router: endpoint of a Zenoh router to connect every process to, in client mode,
    instead. external_modules: start no module processes; they are started by hand, e.g. on
    other hosts. external_world: start no world process; one is started by hand (a simulator
    elsewhere, or real modules' hardware process), and must serve this run's settings. secure:
    start a router with user/password authentication and access control (see launch.secure)
    and connect every process to it with its own credentials. secure_listen: another endpoint
    that router listens on, for modules on other hosts (it always listens on the loopback port).
    verbose: the world, broadcaster and modules log at debug level (``-v``). step_deadline_s:
    the world's wait for a module's set-points (s of wall time; realtime: how long a tick may
    go unanswered); the modules wait half as long for a neighbour's clock and three quarters as
    long for a window's reward."""

    sync: str = "lockstep"
    trace: bool = False
    robot_name: str = "robot"
    restart_failed: bool = False
    port: int | None = None
    router: str | None = None
    external_modules: bool = False
    external_world: bool = False
    secure: bool = False
    secure_listen: str | None = None
    verbose: bool = False
    step_deadline_s: float = 2.0

    def with_port(self) -> DistributedOptions:
        """These options with their loopback port chosen (a free one unless given; none with a
        router), so that the run can record where it listens."""
        if self.port is not None or self.router is not None:
            return self
        return dataclasses.replace(self, port=free_tcp_port())

    def refusal(self, config: RunConfig) -> str | None:
        """Why these options cannot run ``config``, if they cannot (checked before anything starts)."""
        if self.secure and config.morphosis:
            return ("--secure cannot be combined with --attach/--detach: the router's access rules "
                    "are written for the robot's links at the start")
        return None


@dataclass(frozen=True)
class Network:
    """How the processes reach each other: the endpoint, the Zenoh flags of the world and of
    every other child, and each process's credentials (secure mode)."""

    endpoint: str
    port: int | None
    world_flags: list[str]
    child_flags: list[str]
    credentials: dict[str, list[str]] = field(default_factory=dict)
    router_config: Path | None = None
    launcher_config: Path | None = None

    def launcher_session(self) -> zenoh.Session:
        peer = self.router_config is None and self.world_flags[0] == "--listen"

        def config() -> zenoh.Config:
            if peer:
                return zenoh_config(connect=[self.endpoint], listen=["tcp/127.0.0.1:0"])
            return zenoh_config(connect=[self.endpoint], mode="client", config_file=self.launcher_config)

        try:
            return open_retrying(config)
        except zenoh.ZError as err:
            nobody = "; is a Zenoh router (roombots router) listening there?" if self.router_config is None and not peer \
                and str(err).startswith(CONNECT_FAILURE) else ""
            raise EngineError(f"cannot open a Zenoh session to {self.endpoint}: {zenoh_error_text(err)}{nobody}") from None


def router_network(router: str) -> Network:
    """Every process a client of the Zenoh router at this endpoint (`run --router`)."""
    flags = ["--connect", router, "--mode", "client", "--no-scouting"]
    return Network(router, None, flags, flags)


def plan_network(options: DistributedOptions, out_dir: Path, morphology: Morphology) -> Network:
    if options.router:
        return router_network(options.router)
    client = ["--mode", "client", "--no-scouting"]
    port = options.with_port().port
    endpoint = loopback_endpoint(port)
    if options.secure:
        listen = [endpoint, *([options.secure_listen] if options.secure_listen else [])]
        secure = write_secure_configs(out_dir / "secure", options.robot_name, morphology.neighbours(), listen)
        flags = ["--connect", endpoint, *client]
        credentials = {name: ["--zenoh-config", str(path)] for name, path in secure.clients.items()}
        return Network(endpoint, port, flags, flags, credentials, secure.router, secure.clients["launcher"])
    return Network(endpoint, port, ["--listen", endpoint, "--no-scouting"],
                   ["--connect", endpoint, "--listen", "tcp/127.0.0.1:0", "--no-scouting"])


def started_elsewhere(argv: list[str], secure_listen: str | None) -> list[str]:
    """A child's argv as printed for starting it by hand: under --secure-listen it connects to
    that endpoint, where the router listens for other hosts, not to the loopback one (a
    wildcard address, 0.0.0.0 or [::], then stands for this host's)."""
    if secure_listen is None or "--connect" not in argv:
        return argv
    at = argv.index("--connect") + 1
    return [*argv[:at], secure_listen, *argv[at + 1:]]


WILDCARD_HOSTS = ("0.0.0.0", "::")


def _reaching_this_host_only(endpoint: str, loopback: bool) -> str | None:
    """The host of ``endpoint`` as the endpoint writes it (an IPv6 one in brackets) if it is a
    wildcard address or, with ``loopback``, this host's loopback: an address that reaches
    this host from this host only. None otherwise, also for an endpoint of no host."""
    address = host_and_port(endpoint)
    if address is None:
        return None
    host = address[1]
    if host in WILDCARD_HOSTS or (loopback and _is_loopback(host)):
        return f"[{host}]" if ":" in host else host
    return None


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name
        return host == "localhost"


def by_hand_warning(options: DistributedOptions) -> str | None:
    """What to say before printing the commands of processes to start by hand that can reach
    the run from this host only: module commands that connect to the loopback port, commands
    that connect to a --router at a loopback or wildcard address, or to a wildcard
    --secure-listen address."""
    if options.external_modules and not (options.router or options.secure_listen):
        return ("the module commands below connect to this host's loopback port: for modules on other hosts, run "
                "with --router, or --secure --secure-listen")
    if not (options.external_modules or options.external_world):
        return None
    if options.router is not None and (host := _reaching_this_host_only(options.router, loopback=True)):
        return (f"the commands below connect to the router at {options.router}, an address that reaches it from this "
                f"host only: on another host, put this host's address in place of {host}")
    if options.secure_listen is None or not (host := _reaching_this_host_only(options.secure_listen, loopback=False)):
        return None
    return (f"the commands below connect to {options.secure_listen}, which reaches the router from this host only: "
            f"on another host, put this host's address in place of {host}")


def warn_of_reach(warning: str, out_dir: Path) -> None:
    """Log by_hand_warning's line, and write it to DIR/BY_HAND_COMMANDS as a comment above the
    commands it is about: whoever copies them from the file reads it too."""
    with open(out_dir / BY_HAND_COMMANDS, "a") as stream:
        stream.write(f"# {warning}\n")
    log.warning("%s", warning)


def print_for_starting_by_hand(what: str, argv: list[str], secure_listen: str | None, out_dir: Path) -> None:
    """Log the command that starts a process the launcher waits for (``python -m argv``, as
    ``started_elsewhere`` has it), and add it to DIR/BY_HAND_COMMANDS."""
    command = f"python3 -m {shlex.join(started_elsewhere(argv, secure_listen))}"
    with open(out_dir / BY_HAND_COMMANDS, "a") as stream:  # first: whoever sees the line finds the file holding it
        stream.write(command + "\n")
    log.warning("waiting for %s: %s", what, command)


def _dispatch(collector: Collector, inbox: Inbox, key: str, payload: bytes) -> None:
    try:
        parsed = keys.parse_key(key)
        if parsed.kind == "reward":
            collector.on_reward(Reward.decode(payload))
        elif parsed.kind == "status":
            status = Status.decode(payload)
            if status.module != parsed.module:  # under --secure a module may publish on its own key only
                raise MessageError(f"status of {status.module!r} on {key}")
            collector.on_status(status)
        elif parsed.kind == "halt":
            halt = Halt.decode(payload)
            if halt.module != parsed.module:
                raise MessageError(f"halt of {halt.module!r} on {key}")
            collector.on_halt(halt)
        elif parsed.kind == "event":
            collector.on_event(Event.decode(payload))
    except (MessageError, ValueError) as err:
        inbox.drop(key, err)


NAME_CHECK_S = 2.0
"""Wall seconds a run on a shared router waits for another launcher of its robot's name to answer."""


class NameTaken(EngineError):
    """Another launcher on the router runs a robot of this run's name."""


def session_of_a_free_name(net: Network, robot: str, router: str) -> zenoh.Session:
    """The launcher's session on a shared router, once no other launcher there runs a robot of
    this name; NameTaken if one does, EngineError if the router does not answer. Two robots
    of one name would take each other's messages for their own, and both runs would end
    'completed' with a mixed-up robot. The refused run's clean-up must not reach the other
    robot (its stop on the robot's control key), so the session is closed before it."""
    session = net.launcher_session()
    if wait_until_read(session, robot, NAME_CHECK_S):
        session.close()
        raise NameTaken(f"a robot named {robot!r} already runs on the router {router} (its launcher answers there): "
                        "give this run a --name of its own")
    return session


def router_refusal(options: DistributedOptions) -> str | None:
    """Why a `--router` run cannot start there (a launcher of its robot's name answers), or None;
    EngineError if the router does not answer. Asked before the run's directory is touched;
    run_distributed asks again once it is up (two runs of one name started at one moment)."""
    try:
        session_of_a_free_name(router_network(options.router), options.robot_name, options.router).close()
    except NameTaken as err:
        return str(err)
    return None


def run_distributed(
    config: RunConfig,
    morphology: Morphology,
    recorder: RunRecorder,
    progress=None,
    options: DistributedOptions = DistributedOptions(),
) -> None:
    """Run the experiment as separate processes. Raises EngineError if the world or the
    broadcaster fails, or a module that restart_failed cannot bring back; a module that dies
    without restart_failed has its joints locked and the run goes on (the world's module_lost
    or module_unresponsive event)."""
    if (why := options.refusal(config)) is not None:
        raise EngineError(why)
    robot = options.robot_name
    out_dir = recorder.out_dir
    log_dir = out_dir / "logs"
    log_dir.mkdir(exist_ok=True)
    spec_path = out_dir / "world.json"
    run_id = new_run_id()
    spec_path.write_text(json.dumps(world_spec(config, morphology, run_id), indent=2))
    net = plan_network(options, out_dir, morphology)
    if (warning := by_hand_warning(options)) is not None:
        warn_of_reach(warning, out_dir)
    startup = ["--startup-timeout", str(int(EXTERNAL_START_S))] if options.external_modules else []
    verbose = ["-v"] if options.verbose else []
    children = Children()
    collector = Collector(config, morphology, recorder, progress)
    session = tracer = None
    inbox = Inbox()
    gave_up = ""  # why, for the processes started by hand
    external_world_up: Callable[[], bool] = lambda: False  # a world started by hand, once its token is watched
    try:
        if options.router:  # before anything starts: see session_of_a_free_name
            session = session_of_a_free_name(net, robot, options.router)
        if net.router_config is not None:
            children.start("router", ["launch", "router", "--zenoh-config", str(net.router_config)], log_dir)
            _wait_for_port(net.port, "router", children.procs["router"], log_dir)
        world_argv = ["world_sim", "--robot", robot, "--run-config", str(spec_path), "--sync", options.sync,
                      *net.world_flags, *startup, *verbose, "--deadline", str(options.step_deadline_s),
                      *net.credentials.get("world", [])]
        if options.external_world:
            print_for_starting_by_hand("the world", world_argv, options.secure_listen, out_dir)
        else:
            children.start("world", world_argv, log_dir)
        if net.world_flags[0] == "--listen":
            _wait_for_port(net.port, "world", children.procs.get("world"), log_dir,
                           EXTERNAL_START_S if options.external_world else 30.0)
        if session is None:
            session = net.launcher_session()
        serve_receipts(session, robot)
        tokens = TokenWatch(session, robot)
        router_gone = (first_reason(child_gone(children, "router", "the secure router", log_dir),
                                    router_link_gone(session, options.router or "of --secure"))
                       if options.router or options.secure else lambda: None)
        if options.external_world:
            external_world_up = functools.partial(tokens.up, "world")
            wait_for_external_world(session, robot, spec_path, router_gone)

            def world_gone() -> str | None:
                return None if tokens.up("world") else "the world's liveliness token is gone"
        else:
            world_gone = child_gone(children, "world", "the world process", log_dir, ended_well=WORLD_END_UNHEARD)
        for key in (keys.reward_key(robot), keys.all_status(robot), keys.all_halts(robot), keys.event_key(robot)):
            inbox.subscribe(session, key)
        if options.trace:
            from bus.trace import TraceWriter

            tracer = TraceWriter(out_dir / "trace.mcap", robot, morphology.neighbours())
            # The launcher's own stop is recorded where it is sent: delivered back to this session
            # it may come after the trace is closed.
            session.declare_subscriber(keys.robot_wildcard(robot),
                                       lambda s: tracer.record(str(s.key_expr), time.time_ns(), s.payload.to_bytes()),
                                       allowed_origin=zenoh.Locality.REMOTE)
        children.start("reward", ["reward_broadcaster", "--robot", robot, "--wait-for-launcher", *net.child_flags,
                                  *verbose, *net.credentials.get("reward", [])], log_dir)
        checkpoints = out_dir / "checkpoints"
        checkpoints.mkdir(exist_ok=True)
        lives: Counter[str] = Counter()

        def start_module(module_id: str) -> None:
            """Start a module, or print its command; a module attached again after its detach is a
            new module, whose restart must not resume its former life's checkpoint."""
            lives[module_id] += 1
            life_dir = checkpoints if lives[module_id] == 1 else checkpoints / f"life{lives[module_id]}"
            life_dir.mkdir(exist_ok=True)
            argv = ["module_agent", "--robot", robot, "--module", module_id, "--run", run_id, "--sync", options.sync,
                    "--wait-for-launcher", *net.child_flags, "--checkpoint-dir", str(life_dir),
                    *verbose, "--deadline", str(options.step_deadline_s / 2),
                    "--reward-wait", str(options.step_deadline_s * 3 / 4),
                    *net.credentials.get(f"module-{module_id}", [])]
            if options.external_modules:
                print_for_starting_by_hand(f"module {module_id}", argv, options.secure_listen, out_dir)
            else:
                children.start(f"module-{module_id}", argv, log_dir, checkpoint=life_dir / f"{module_id}.json")

        for module_id in morphology.module_ids:
            start_module(module_id)
        unfinished = supervise(children, collector, inbox, recorder, options.restart_failed, log_dir, start_module,
                               external_modules=options.external_modules, world_gone=world_gone,
                               router_gone=router_gone, silent=tokens)
        if unfinished:
            log.warning("no final report from module %s within %g s of the world's end (hung, or stopped): the run "
                        "is closed without it", ", ".join(sorted(unfinished)), FINAL_REPORT_WAIT_S)
        with stop_signals_ignored():  # the run is complete: a signal now would only mark it interrupted
            let_children_end(children, reported=set(collector.final))
    except EngineError as failed:
        gave_up = str(failed)[:MAX_REASON_CHARS]
        raise
    finally:
        with stop_signals_ignored():
            _clean_up(robot, children, session, tracer, inbox, collector, recorder, gave_up, external_world_up)


def let_children_end(children: Children, reported: set[str], wait_s: float = OWN_EXIT_WAIT_S) -> None:
    """Give the children of a complete run wait_s of wall time, all together, to end on their
    own before the clean-up stops them: not the router (it serves the others until they are
    done, and ends only when stopped), and of the modules only those ``reported`` (their final
    report is in): one without it is hung, or was detached, and would not end on its own."""
    deadline = time.monotonic() + wait_s
    for name, p in children.procs.items():
        module = module_of(name)
        if name == "router" or (module is not None and module not in reported):
            continue
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            break  # the clean-up stops what is left


def _clean_up(robot: str, children: Children, session, tracer, inbox: Inbox, collector: Collector,
              recorder: RunRecorder, gave_up: str = "", external_world_up: Callable[[], bool] = lambda: False) -> None:
    """Stop every process (gave_up: why the run failed, "" if it did not), finish the trace
    and write what the reports still hold. A world started by hand (``external_world_up()``:
    its token is up) is given STOP_GRACE_S to end on the stop before the modules are stopped,
    as Children.stop does with its own world."""
    if session is not None:
        stop = Control(STOP, gave_up).encode()
        try:
            session.put(keys.control_key(robot), stop)
        except zenoh.ZError:
            pass
        if tracer is not None:
            tracer.record(keys.control_key(robot), time.time_ns(), stop)
        deadline = time.monotonic() + STOP_GRACE_S
        while external_world_up() and time.monotonic() < deadline:
            time.sleep(0.05)
    children.stop()
    if tracer is not None:
        tracer.close()
    if session is not None:
        session.close()
    # Also when the run is stopped or fails: the reports that arrived but were not handled
    # yet, and the θ rows still waiting for a silent module's report (up to LATE_REPORT_S),
    # are what ran, and are written.
    try:
        for item in inbox.pending():
            _dispatch(collector, inbox, *item)
    finally:  # a row that cannot be written (a full disk) must not cost the others and the counts
        collector.close()
        recorder.extra_summary["launcher_dropped_messages"] = inbox.dropped


WORLD_END_UNHEARD = ("the world process finished, but the launcher did not get its last messages in time (was the "
                     "launcher stopped, or its host too busy to read them?); see {log}")
"""Why the run failed when the world ended well (exit code 0) before the launcher heard its end."""


def child_gone(children: Children, name: str, what: str, log_dir: Path,
               ended_well: str | None = None) -> Callable[[], str | None]:
    """How a process the launcher started itself (the world, the router of --secure) is
    watched: by its exit. ``what`` names it in the reason; ``ended_well``, with {log}, says
    why instead for an exit with code 0."""

    def gone() -> str | None:
        proc = children.procs.get(name)
        if proc is None or proc.poll() is None:
            return None
        log_file = log_dir / f"{name}.log"
        if proc.returncode == 0 and ended_well is not None:
            return ended_well.format(log=log_file)
        return exited(what, proc.returncode, log_file)

    return gone


def first_reason(*watches: Callable[[], str | None]) -> Callable[[], str | None]:
    """A watch that says the first reason one of ``watches`` gives, or None."""
    return lambda: next((why for watch in watches if (why := watch()) is not None), None)


class Loss:
    """A watch (a callable saying why something is gone, or None) and since when its loss has
    held without a break, so that a link lost for a moment is forgiven and a later loss gets
    the whole grace again."""

    def __init__(self, watch: Callable[[], str | None], clock=time.monotonic):
        self._watch, self._clock = watch, clock
        self._since: float | None = None

    def check(self) -> str | None:
        """The watch's reason now (None: nothing is gone)."""
        why = self._watch()
        if why is None:
            self._since = None
        elif self._since is None:
            self._since = self._clock()
        return why

    def lasting(self) -> bool:
        """Whether the last check's loss has held for more than GONE_GRACE_S."""
        return self._since is not None and self._clock() - self._since > GONE_GRACE_S

    def forget(self) -> None:
        """A loss that does not count (the watch cannot tell now): the next one gets the whole grace."""
        self._since = None


def router_link_gone(session: zenoh.Session, router: str) -> Callable[[], str | None]:
    """How a router given by --router is watched: through the launcher's own link to it. Every
    process reaches the others through it, so without it the run cannot go on (and its
    processes would wait for ever for messages that cannot come). A client session's link
    to a Zenoh peer given as --router counts too."""

    def gone() -> str | None:
        linked = session.info.routers_zid() or session.info.peers_zid()
        return None if linked else f"the launcher lost its link to the router {router}"

    return gone


def wait_for_external_world(session: zenoh.Session, robot: str, spec_path: Path,
                            router_gone: Callable[[], str | None] = lambda: None) -> None:
    """Wait for a world started by hand to serve this run's settings; EngineError if it serves
    others, or none answers within EXTERNAL_START_S, or the router is gone for GONE_GRACE_S
    meanwhile (no world could answer)."""
    router = Loss(router_gone)
    try:
        served = query(session, keys.settings_key(robot), Settings, EXTERNAL_START_S,
                       stop=lambda: router.check() is not None and router.lasting())
    except (TimeoutError, Unusable) as err:  # Unusable: only malformed answers (a world of another version)
        if (why := router.check()) is not None:
            raise EngineError(f"before a world answered, {why}") from None
        raise EngineError(str(err) if isinstance(err, Unusable) else
                          f"no world answered within {EXTERNAL_START_S:.0f} s") from None
    theirs, own = json.loads(served.json_text), json.loads(spec_path.read_text())["serve"]
    if theirs != own:
        raise EngineError(f"the world serves other settings than this run's ({', '.join(differing_keys(theirs, own))} "
                          f"differ); start it with --run-config {spec_path}")


_ABSENT = object()
"""differing_keys' value of a key that one of the objects lacks (a null is a value)."""


def differing_keys(served: object, own: object, prefix: str = "") -> list[str]:
    """The dotted keys at which two settings objects differ (the whole, "settings", if they are
    not both objects), sorted."""
    if not (isinstance(served, dict) and isinstance(own, dict)):
        return [] if served == own else [prefix.rstrip(".") or "settings"]
    return sorted(key for name in served.keys() | own.keys()
                  for key in differing_keys(served.get(name, _ABSENT), own.get(name, _ABSENT), f"{prefix}{name}."))


HUNG_AFTER_S = 5.0
"""Wall seconds a process's liveliness token may be gone while the process runs before it is
taken for stopped (a process that ends closes its session first, and is gone well within this)."""


class TokenWatch:
    """The world's and the broadcaster's liveliness tokens. ``up("world")`` is how a world
    started by hand is watched. For the launcher's own processes, a token that went while its
    process runs is a process stopped (SIGSTOP) or frozen as a whole, which its exit would
    never tell (a process hung in Python keeps its token: Zenoh's threads still answer).
    Called, it names those whose token has been gone for longer than HUNG_AFTER_S."""

    WATCHED = {"world": ("world", "the world process"), "reward": ("reward", "the reward broadcaster")}
    """Child name -> the role (and ident) of its token, and what it is called in messages."""

    def __init__(self, session: zenoh.Session, robot: str, clock=time.monotonic):
        self._clock = clock
        self._lock = threading.Lock()
        self._up: set[str] = set()
        self._gone_since: dict[str, float] = {}
        self._restarted: set[str] = set()
        """Children started again whose new process has not shown its token yet."""
        self._subscribers = [
            session.liveliness().declare_subscriber(keys.liveliness_key(robot, role, role),
                                                    functools.partial(self._on_token, name), history=True)
            for name, (role, _) in self.WATCHED.items()]

    def _on_token(self, name: str, sample: zenoh.Sample) -> None:
        with self._lock:
            if sample.kind != zenoh.SampleKind.DELETE:
                self._up.add(name)
                self._gone_since.pop(name, None)
                self._restarted.discard(name)
            elif name not in self._restarted:  # else the former process's, late
                self._up.discard(name)
                self._gone_since.setdefault(name, self._clock())

    def up(self, name: str) -> bool:
        """Whether the token of ``name`` (world, reward) is up now."""
        with self._lock:
            return name in self._up

    def __call__(self) -> list[str]:
        now = self._clock()
        with self._lock:
            return sorted(name for name, since in self._gone_since.items() if now - since > HUNG_AFTER_S)

    def forget(self, name: str) -> None:
        """A child started again: the token its former process took away (also one whose going
        is heard only now) is not the new one's, watched from when it first shows."""
        with self._lock:
            self._gone_since.pop(name, None)
            self._restarted.add(name)


class NeverSilent:
    """No child watched through its token (TokenWatch's interface to supervise)."""

    def __call__(self) -> list[str]:
        return []

    def forget(self, name: str) -> None:
        pass


def supervise(children: Children, collector: Collector, inbox: Inbox, recorder: RunRecorder,
              restart_failed: bool, log_dir: Path, start_module, external_modules: bool,
              world_gone: Callable[[], str | None], router_gone: Callable[[], str | None] = lambda: None,
              silent: TokenWatch | NeverSilent = NeverSilent(), clock=time.monotonic) -> set[str]:
    """Record what the processes report until the run is over, and return the modules still
    running whose final report did not come (Collector.done's wait); start attached modules
    (``start_module(id)``); restart or give up on processes that die. Modules started
    elsewhere (external_modules) are waited for as if they were running here; the run is
    given up on once ``router_gone()`` or ``world_gone()`` has said why for GONE_GRACE_S; a
    child that ``silent()`` names while it runs is killed, and its death handled as any other.
    The processes are checked every CHECK_INTERVAL_S of wall time (``clock``), however busy
    the inbox is."""
    kept = f"results up to then are kept in {recorder.out_dir}"
    router = Loss(router_gone, clock)
    world = Loss(lambda: None if collector.finished_at is not None else world_gone(), clock)
    next_check = clock()
    elsewhere = collector.modules_at(collector.config.n_ticks) if external_modules else frozenset()

    def take(item: tuple[str, bytes]) -> None:
        _dispatch(collector, inbox, *item)
        while collector.attached:
            start_module(collector.attached.pop(0))

    def fallen() -> list[str]:
        """The processes that ended with an error, less the world and router (watched apart) and
        a detached module's (the world would refuse it); EngineError if one could not go on."""
        names = [name for name in children.exited_early()
                 if name not in ("world", "router") and module_of(name) not in collector.detached]
        for name in names:
            if (code := children.procs[name].returncode) == EXIT_UNUSABLE:  # what it was given: a restart ends alike
                raise EngineError(f"{exited(name, code, log_dir / f'{name}.log')}; {kept}")
        return names

    while not collector.done(children.running_modules() | elsewhere):
        # A stop that landed between a report's taking from the inbox and its handling lost it.
        with signals_deferred():
            item = inbox.get(CHECK_INTERVAL_S)
            if item is not None:
                take(item)
        now = clock()
        if now < next_check:
            continue
        next_check = now + CHECK_INTERVAL_S
        if (why := collector.halted()) is not None:
            raise EngineError(f"{why}; {kept}")
        collector.flush_estimates()
        router_why = router.check()
        if router.lasting():
            raise EngineError(f"before the run completed, {router_why}; {kept}")
        if router_why is not None:  # the world cannot be heard without it: its grace starts once the router is back
            world.forget()
        elif (world_why := world.check()) is not None and world.lasting():
            raise EngineError(f"before the run completed, {world_why}; {kept}")
        silent_now = silent() if router_why is None else []  # without the router every token goes
        # In peer mode the world links the others: the broadcaster's token may go with it.
        for name in ["world"] if "world" in silent_now else silent_now:
            proc = children.procs.get(name)
            if proc is not None and proc.poll() is None and not (name == "world" and collector.finished_at is not None):
                log.warning("%s stopped answering (its liveliness token went while it runs: stopped, or frozen); "
                            "killing it", TokenWatch.WATCHED[name][1])
                proc.kill()
                proc.wait()
        for name in fallen():
            code, log_file = children.procs[name].returncode, log_dir / f"{name}.log"
            if restart_failed:
                if children.restarts.get(name, 0) >= MAX_RESTARTS:
                    raise EngineError(f"{exited(name, code, log_file, f' after {MAX_RESTARTS} restarts')}; {kept}")
                log.warning("%s; restarting it", exited(name, code, log_file))
                children.restart(name, log_dir)
                silent.forget(name)
                if (module := module_of(name)) is not None:
                    with signals_deferred():  # the former process's last reports, if still queued
                        for item in inbox.pending():
                            take(item)
                    collector.restarted(module)
                recorder.event(recorder.heard_until_s, "process_restarted", process=name)
            elif name == "reward":
                raise EngineError(f"{exited('the reward broadcaster', code, log_file)}; without it no "
                                  f"window is measured (--restart-failed restarts it); {kept}")
    fallen()  # a module that could not go on and sent no Halt (of another make) ends with no final report
    return collector.unfinished(children.running_modules() | elsewhere)
