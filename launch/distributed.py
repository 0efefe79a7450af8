"""The Zenoh engine: one process per module, a world process and a reward broadcaster.

The launcher starts them on loopback with explicit endpoints (multicast scouting off),
records what they report into the run directory, and always stops every child: on
completion, on Ctrl-C or SIGTERM, and, through the children's parent-death signal, even
when the launcher itself is killed.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from bus import keys
from bus.runtime import Inbox
from bus.schema import Control, Event, MessageError, Reward, Status
from bus.session import free_tcp_port, loopback_endpoint, zenoh_config
from launch.config import WINDOWS_PER_ITERATION, RunConfig
from launch.recorder import RunRecorder
from world_sim.morphology import SHIPPED, Morphology

log = logging.getLogger(__name__)
STOP_GRACE_S = 3.0


class EngineError(RuntimeError):
    """A child process failed; the message says which and how."""


def world_spec(config: RunConfig, morphology_source: str) -> dict:
    """The world's run config (DIR/world.json): everything the world process needs, and
    the settings it serves to the modules and the broadcaster."""
    return {
        "morphology": morphology_source,
        "world": config.to_dict()["world"],
        "n_ticks": config.n_ticks,
        "failures": [{"module": f.module, "tick": config.failure_tick(f)} for f in config.failures],
        "serve": {
            "controller": config.controller_settings().to_dict(),
            "reward": config.to_dict()["reward"],
            "n_ticks": config.n_ticks,
        },
    }


@dataclass
class Children:
    """The processes the launcher started, stopped together."""

    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self, name: str, argv: list[str], log_dir: Path) -> None:
        env = {**os.environ, "ROOMBOTS_LAUNCHER_PID": str(os.getpid()), "PYTHONUNBUFFERED": "1"}
        stream = open(log_dir / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", *argv], stdout=stream, stderr=subprocess.STDOUT,
                                            env=env, start_new_session=True)
        stream.close()

    def failed(self) -> list[str]:
        return [f"{name} (exit code {p.returncode})" for name, p in self.procs.items() if p.poll() not in (None, 0)]

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for p in self.procs.values():
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise EngineError(f"the world process exited with code {proc.returncode} during start-up")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise EngineError(f"the world did not listen on port {port} within {timeout_s} s")


class Collector:
    """Turns the processes' reports into rows of the run's files."""

    def __init__(self, config: RunConfig, modules: tuple[str, ...], recorder: RunRecorder, progress):
        self.config, self.modules, self.recorder, self.progress = config, modules, recorder, progress
        self.kinds: dict[int, str] = {}
        self.rewards: list[Reward] = []
        self.statuses: dict[int, dict[str, Status]] = {}
        self.final: dict[str, Status] = {}
        self.timing_seen = False

    def done(self) -> bool:
        return len(self.final) == len(self.modules) and not self.rewards and self.timing_seen

    def on_event(self, event: Event) -> None:
        fields = json.loads(event.fields_json)
        if event.event == "timing":
            self.recorder.extra_summary.update(fields)
            self.timing_seen = True
        else:
            self.recorder.event(event.sim_time_s, event.event, **fields)

    def on_status(self, status: Status) -> None:
        if status.module not in self.modules:
            return
        if status.final:
            self.final[status.module] = status
            if len(self.final) == len(self.modules):
                t = self.config.n_ticks * self.config.control_period_s
                self.recorder.theta(self.config.n_windows // WINDOWS_PER_ITERATION, t,
                                    {m: s.theta for m, s in self.final.items()})
            return
        self.kinds.setdefault(status.window, status.kind)
        if status.window > 0 and status.window % WINDOWS_PER_ITERATION == 0:
            reports = self.statuses.setdefault(status.window, {})
            reports[status.module] = status
            if len(reports) == len(self.modules):
                t = status.window * self.config.ticks_per_window * self.config.control_period_s
                self.recorder.theta(status.window // WINDOWS_PER_ITERATION, t, {m: s.theta for m, s in reports.items()})
                del self.statuses[status.window]
        self._flush_rewards()

    def on_reward(self, reward: Reward) -> None:
        self.rewards.append(reward)
        self._flush_rewards()

    def _flush_rewards(self) -> None:
        while self.rewards and self.rewards[0].window in self.kinds:
            reward = self.rewards.pop(0)
            self.recorder.reward(reward.window, reward.t_end_s, reward.reward_m_s, self.kinds.pop(reward.window))
            if self.progress:
                self.progress(self.recorder)


def run_distributed(
    config: RunConfig,
    morphology: Morphology,
    recorder: RunRecorder,
    progress=None,
    sync: str = "lockstep",
    trace: bool = False,
    robot_name: str = "robot",
) -> None:
    """Run the experiment as separate processes; raises EngineError if a process fails."""
    out_dir = recorder.out_dir
    log_dir = out_dir / "logs"
    log_dir.mkdir(exist_ok=True)
    spec_path = out_dir / "world.json"
    source = config.robot if config.robot in SHIPPED else str(Path(config.robot).resolve())
    spec_path.write_text(json.dumps(world_spec(config, source), indent=2))
    port = free_tcp_port()
    endpoint = loopback_endpoint(port)
    own = ["--listen", "tcp/127.0.0.1:0", "--no-scouting"]
    children = Children()
    collector = Collector(config, morphology.module_ids, recorder, progress)
    session = None
    tracer = None
    try:
        children.start("world", ["world_sim", "--robot", robot_name, "--run-config", str(spec_path), "--sync", sync,
                                 "--listen", endpoint, "--no-scouting"], log_dir)
        _wait_for_port(port, children.procs["world"])
        session = zenoh.open(zenoh_config(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))
        inbox = Inbox()
        for key in (keys.reward_key(robot_name), keys.all_status(robot_name), keys.event_key(robot_name)):
            inbox.subscribe(session, key)
        if trace:
            from bus.trace import TraceWriter

            tracer = TraceWriter(out_dir / "trace.mcap", robot_name, morphology.neighbours())
            session.declare_subscriber(keys.robot_wildcard(robot_name),
                                       lambda s: tracer.record(str(s.key_expr), time.time_ns(), s.payload.to_bytes()))
        children.start("reward", ["reward_broadcaster", "--robot", robot_name, "--connect", endpoint, *own], log_dir)
        for module_id in morphology.module_ids:
            children.start(f"module-{module_id}", ["module_agent", "--robot", robot_name, "--module", module_id,
                                                   "--sync", sync, "--connect", endpoint, *own], log_dir)
        world_gone_at = None
        while not collector.done():
            item = inbox.get(0.2)
            if item is not None:
                key, payload = item
                try:
                    kind = keys.parse_key(key).kind
                    if kind == "reward":
                        collector.on_reward(Reward.decode(payload))
                    elif kind == "status":
                        collector.on_status(Status.decode(payload))
                    elif kind == "event":
                        collector.on_event(Event.decode(payload))
                except (MessageError, ValueError) as err:
                    inbox.drop(key, err)
                continue
            failed = children.failed()
            if failed:
                raise EngineError(f"process failed: {', '.join(failed)}; see {log_dir}")
            if children.procs["world"].poll() is not None:
                world_gone_at = world_gone_at or time.monotonic()
                if time.monotonic() - world_gone_at > 2.0:
                    raise EngineError(f"the world exited before the run completed; see {log_dir / 'world.log'}")
        for p in children.procs.values():
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                pass
    finally:
        if session is not None:
            try:
                session.put(keys.control_key(robot_name), Control("stop").encode())
            except zenoh.ZError:
                pass
        children.stop()
        if tracer is not None:
            tracer.close()
        if session is not None:
            session.close()
