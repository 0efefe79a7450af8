"""One Roombots module as its own process: ``python -m module_agent --robot R --module ID``.

The module asks the world for the run's settings and for who is plugged into each of its
connectors, then exchanges clock states with those neighbours only, sends its set-points
to the world every tick and learns from the shared reward. When a module is plugged into
or unplugged from it, the world tells it its new neighbours; when it is itself detached,
it ends.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from pathlib import Path

from bus import keys
from bus.runtime import (HALT_WAIT_S, add_launcher_wait_argument, add_process_arguments, await_launcher, module_id,
                         GONE, Inbox, Unusable, configure_logging, is_stop, make_directory, query, reading,
                         run_process, write_json_atomic)
from bus.schema import (MAX_REASON_CHARS, ClockState, Halt, MessageError, Neighbours, Reward, SetPoints, Settings,
                        Status, Tick)
from bus.session import Sender
from bus.validate import RunCannotGoOn, missing_keys, positive_number, require_count
from module_agent.controller import CHECKPOINT_KEYS, check_checkpoint
from module_agent.learners import starts_iteration
from module_agent.settings import ControllerSettings, build_controller

log = logging.getLogger("module_agent")
REALTIME_CLOCK_MAX_AGE_TICKS = 5
"""In realtime, a neighbour whose latest clock state is older than this many ticks (100 ms at
the default 20 ms control period) counts as unplugged (docs/wire.md §8) rather than being held at
that state: a hung neighbour's frozen phasor, pulling at w = 5 against ω = 5 rad/s, would all
but stop this module's clock."""
REALTIME_BURST_MAX_TICKS = 25
"""In realtime, ticks pending together, up to this many (0.5 s at the default control period),
are each run in order: a world catching up after a stall (of its own or of a loaded host)
releases them in a burst, and skipping to the newest would count the rest as missed, so no
module would learn from the window. A longer backlog means this module itself stopped (it
hung): it skips to the newest, and does not learn from the window it missed ticks of."""


RUN_CHECK_S = 5.0
"""How long a module asks a world that came up again which run it serves (s)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m module_agent",
        description="Run one Roombots module: four coupled Hopf oscillators and a learner. The module "
                    "discovers its neighbours by asking the world (connector handshake) and talks only to them.",
    )
    parser.add_argument("--module", required=True, type=module_id,
                        help="this module's id, as the world's morphology names it")
    parser.add_argument("--run", default=None, metavar="ID",
                        help="the run this module is for, as the launcher's printed command gives it: a world that "
                             "serves another run (one left from an earlier launch, or the next) is refused with exit "
                             "code 2 (default: the run of whichever world answers first)")
    parser.add_argument("--sync", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: wait for neighbours' clocks and the reward every tick (deterministic); "
                             "realtime: use whatever has arrived (default: lockstep)")
    parser.add_argument("--deadline", type=positive_number, default=1.0, metavar="SECONDS",
                        help="lockstep: longest wall time to wait for a neighbour's clock before going on without "
                             "it (default: 1). A tick's waits for the reward and the clocks together last at most "
                             "the longer of --deadline and --reward-wait: keep both below the world's deadline. "
                             "Realtime waits for no clock")
    parser.add_argument("--reward-wait", type=positive_number, default=1.5, metavar="SECONDS",
                        help="longest wall time to wait for a window's reward while the broadcaster is up (none when "
                             "it is gone); without it the module keeps its parameters and skips that update. Keep it "
                             "below the world's deadline (default: 1.5). Realtime waits half a control period")
    parser.add_argument("--checkpoint-dir", type=Path, default=None, metavar="DIR",
                        help="write this module's state (learner and oscillators) to DIR/<module>.json at the start of "
                             "every iteration (atomically), for --resume")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the checkpoint in --checkpoint-dir instead of starting at θ = 0.5")
    add_process_arguments(parser, waits_for="the world to answer")
    add_launcher_wait_argument(parser, "status report")
    return parser


class ModuleProcess:
    """The module's bus shell around its ModuleController."""

    def __init__(self, args: argparse.Namespace, session, checkpoint: dict | None = None):
        """checkpoint: the state to resume from (read_checkpoint), or None to start afresh."""
        self.args = args
        self.session = session
        self.robot, self.me = args.robot, args.module
        self.inbox = Inbox()
        for key in (keys.tick_key(self.robot), keys.reward_key(self.robot), keys.control_key(self.robot),
                    keys.clock_links_into(self.robot, self.me)):
            self.inbox.subscribe(session, key)
        self.inbox.serve(session, keys.rewire_key(self.robot, self.me))
        self.inbox.subscribe_liveliness(session, keys.liveliness_prefix(self.robot, "module"))
        self.inbox.subscribe_liveliness(session, keys.liveliness_key(self.robot, "reward", "reward"))
        self.inbox.subscribe_liveliness(session, keys.liveliness_key(self.robot, "world", "world"))
        self.broadcaster_up = True
        """False while the reward broadcaster's token is gone: then no reward is waited for."""
        self.stopped = False
        self.unrewarded = 0
        """Windows it ran whole whose reward did not come in time (their update skipped)."""
        settings_msg = query(session, keys.settings_key(self.robot), Settings, args.startup_timeout)
        with reading("the world's settings"):
            settings = json.loads(settings_msg.json_text)
            self.settings = ControllerSettings.from_dict(settings["controller"])
            self.n_ticks = require_count("n_ticks", settings["n_ticks"])
        self.run_id = settings.get("run")
        """The run the world serves (None from a world that names none)."""
        if args.run is not None and self.run_id != args.run:
            raise Unusable(f"the world serves another run ({self.run_id}) than this module's command is for "
                           f"({args.run}); start the module with the command of the run that world serves")
        self.world_gone = False
        """Whether the world's token went (a world that comes up then may be another run's)."""
        self.run_unconfirmed = False
        """Whether a world came up after the module's had gone and has not said yet which run it
        serves: its ticks wait until it has."""
        plugged = query(session, keys.neighbours_key(self.robot, self.me), Neighbours, args.startup_timeout)
        try:
            self.neighbours = neighbours_of(plugged, self.me)
        except MessageError as err:
            raise Unusable(f"the world's answer to who is plugged in: {err}") from None
        log.info("connectors %s -> neighbours %s", plugged.connectors, self.neighbours)
        with reading("the world's settings"):  # initial_theta, checked as the learner takes it
            self.controller = build_controller(self.me, self.neighbours, self.settings)
        self.checkpoint_path = args.checkpoint_dir / f"{self.me}.json" if args.checkpoint_dir else None
        if checkpoint is not None:
            try:
                check_written_by(checkpoint, self.me, self.settings.seed)
                self.controller.restore(checkpoint, self.settings.spsa)
            except ValueError as err:  # written by another run
                raise Unusable(f"--resume: {self.checkpoint_path} cannot be resumed in this run: {err}") from None
            log.info("resumed from %s at window %d", self.checkpoint_path, self.controller.window)
        self.pub_setpoints = Sender(session, keys.setpoints_key(self.robot, self.me))
        self.pub_status = Sender(session, keys.status_key(self.robot, self.me))
        self.pub_clock = {n: self._link(n) for n in self.neighbours}
        self.ticks: list[Tick] = []
        self.clocks: dict[tuple[str, int], tuple[float, float]] = {}
        self.latest_clock: dict[str, tuple[int, tuple[float, float]]] = {n: (-1, None) for n in self.neighbours}
        self.link_since: dict[str, int | None] = dict.fromkeys(self.neighbours)
        """First tick whose clock state travels on each link: the first tick this module runs,
        or the tick after which a neighbour was plugged in (None: not known yet)."""
        self.next_tick: int | None = None
        self.live = set(self.neighbours)
        """Neighbours whose process is up; a neighbour that goes away counts as unplugged."""
        self.unplugged: set[str] = set()
        """Former neighbours: clock states they sent before they heard of the rewire are let go."""
        self.rewards: dict[int, float] = {}
        self.waits_end_s = 0.0
        """Monotonic time by which the running tick's waits (reward, then clocks) end."""
        # Like a restarted broadcaster's rewards, a (re)started module's first status reports
        # must reach the launcher, which records them; the world starts ticking it at its token.
        await_launcher(args, session)
        self.token = session.liveliness().declare_token(keys.liveliness_key(self.robot, "module", self.me))

    def _link(self, neighbour: str) -> Sender:
        return Sender(self.session, keys.clock_link_key(self.robot, self.me, neighbour))

    def _rewire(self, plugged: Neighbours) -> None:
        """A module was plugged into or unplugged from this one, or this one was detached."""
        if plugged.module == self.me and not plugged.attached:
            log.info("detached from the robot; stopping")
            self.stopped = True
            return
        neighbours = neighbours_of(plugged, self.me)
        for n in set(neighbours) - set(self.neighbours):
            self.pub_clock[n] = self._link(n)
            self.latest_clock[n] = (-1, None)
            self.link_since[n] = self.next_tick
            self.live.add(n)
            self.unplugged.discard(n)
        for n in set(self.neighbours) - set(neighbours):
            self.pub_clock.pop(n).close()
            del self.latest_clock[n], self.link_since[n]
            self.live.discard(n)
            self.unplugged.add(n)
        log.info("connectors %s -> neighbours %s", plugged.connectors, neighbours)
        self.neighbours = neighbours
        self.controller.set_neighbours(neighbours)

    def _dispatch(self, key: str, payload: bytes) -> None:
        try:
            kind = keys.parse_key(key).kind
            if kind == "tick":
                self.ticks.append(Tick.decode(payload))
            elif kind == "reward":
                reward = Reward.decode(payload)
                self.rewards[reward.window] = reward.reward_m_s
            elif kind == "clock":
                clock = ClockState.decode(payload)
                on_its_link = clock.receiver == self.me and keys.clock_link_key(self.robot, clock.sender, self.me) == key
                if on_its_link and clock.sender in self.unplugged:
                    log.debug("clock state of tick %d from %s, unplugged since: let go", clock.tick, clock.sender)
                    return
                if not on_its_link or clock.sender not in self.neighbours:
                    raise MessageError(f"clock message from {clock.sender} to {clock.receiver} on {key} is not from a neighbour of {self.me}")
                self.clocks[(clock.sender, clock.tick)] = (clock.x, clock.y)
                if clock.tick >= self.latest_clock[clock.sender][0]:
                    self.latest_clock[clock.sender] = (clock.tick, (clock.x, clock.y))
            elif kind == "alive":
                parsed = keys.parse_key(key)
                ident = parsed.ident
                if parsed.role == "reward":
                    self.broadcaster_up = payload != GONE
                elif parsed.role == "world":
                    if payload == GONE and not self.stopped:
                        # Like the broadcaster: a world may come back (a flaky link to another
                        # host); one gone for good is the launcher's to give up on, and its stop ends this.
                        self.world_gone = True
                        log.warning("the world's liveliness token is gone; waiting for its ticks (or the launcher's stop)")
                    elif payload != GONE and self.world_gone:
                        self.world_gone, self.run_unconfirmed = False, True
                elif ident in self.neighbours:
                    (self.live.discard if payload == GONE else self.live.add)(ident)
            elif kind == "control":
                if is_stop(payload):
                    self.stopped = True
            elif kind == "rewire":
                self._rewire(Neighbours.decode(payload))
        except (MessageError, ValueError) as err:
            self.inbox.drop(key, err)

    def _run_confirmed(self) -> bool:
        """Whether the world that came up after this module's had gone serves this module's run:
        the same world (a flaky link), or the next run's, whose launcher this module's, killed,
        left it running (Unusable then: it would run that world's ticks as its own). False while
        it does not answer (asked again on the next round; its ticks wait)."""
        try:
            served = query(self.session, keys.settings_key(self.robot), Settings, RUN_CHECK_S)
        except TimeoutError:
            log.warning("the world that came up has not said which run it serves within %g s; its ticks wait",
                        RUN_CHECK_S)
            return False
        with reading("the world's settings"):
            run_id = json.loads(served.json_text).get("run")
        if run_id != self.run_id:
            raise Unusable(f"the world that came up serves another run ({run_id}; this process ran in {self.run_id}): "
                           "its launcher was killed, and this process is left over; start the module with the command "
                           "of the run that world serves")
        log.info("the world is back")
        self.run_unconfirmed = False
        return True

    def _pump(self, timeout_s: float) -> None:
        item = self.inbox.get(timeout_s)
        while item is not None:
            self._dispatch(*item)
            item = self.inbox.get(0.0)

    def _wait_for(self, ready, what: str, timeout_s: float) -> bool:
        """Pump the inbox until ready() or timeout_s (0: only what is in already) have passed."""
        deadline = time.monotonic() + timeout_s
        if timeout_s <= 0:
            self._pump(0.0)
        while not ready():
            left_s = deadline - time.monotonic()
            if self.stopped or left_s <= 0:
                if not self.stopped:
                    log.warning("gave up waiting for %s after %.3g s", what, timeout_s)
                return False
            self._pump(min(0.05, left_s))  # not past the deadline: realtime's is 10 ms
        return True

    def _reward_for(self, tick: int) -> float | None:
        window = tick // self.settings.ticks_per_window - 1
        if tick == 0 or not self.controller.starts_window(tick) or self.controller.window != window:
            return None  # no window ends here, or this module did not run it (it just joined)
        # A module that missed ticks of the window does not learn from it, so does not wait for it.
        ran_it_whole = self.controller.ran_window_before(tick - tick % self.settings.ticks_per_window)
        if ran_it_whole and self.broadcaster_up:
            # Realtime waits for nobody: at most half a control period.
            timeout_s = self.args.reward_wait if self.args.sync == "lockstep" else self.settings.control_period_s / 2
            self._wait_for(lambda: window in self.rewards or not self.broadcaster_up,
                           f"the reward of window {window}", timeout_s)
        reward = self.rewards.pop(window, None)
        if ran_it_whole and reward is None:
            self.unrewarded += 1
        log.debug("window %d: reward %s m/s", window, "none" if reward is None else f"{reward:.6f}")
        for stale in [w for w in self.rewards if w < window]:  # of windows it missed whole: never asked for
            del self.rewards[stale]
        return reward

    def _neighbour_clocks(self, tick: int) -> dict[str, tuple[float, float]]:
        if tick == 0:
            return {}
        if self.args.sync == "lockstep":
            # Wait for live neighbours heard from lately, or whose first message on the link is
            # due; one that hangs is waited for once (the deadline) and then not until it speaks again.
            expected = [n for n in self.neighbours if n in self.live and tick - 1 >= self.link_since[n]
                        and (self.latest_clock[n][0] >= tick - 2 or self.link_since[n] == tick - 1)]
            # What the reward took comes off the clocks' wait: the two together must stay below
            # the world's deadline, or a slow broadcaster and a dying neighbour in one tick would
            # get this healthy module locked.
            left_s = max(0.0, min(self.args.deadline, self.waits_end_s - time.monotonic()))
            self._wait_for(lambda: all((n, tick - 1) in self.clocks for n in expected), f"clocks of tick {tick - 1}",
                           left_s)
            inputs = {n: self.clocks[(n, tick - 1)] for n in self.neighbours if (n, tick - 1) in self.clocks}
            self.clocks = {k: v for k, v in self.clocks.items() if k[1] >= tick}
            return inputs
        # Realtime: each live neighbour's newest state of a recent tick before this one. Not of a
        # later tick: by the time a burst of ticks is run here, the neighbour may have sent those.
        oldest = tick - 1 - REALTIME_CLOCK_MAX_AGE_TICKS
        self.clocks = {k: v for k, v in self.clocks.items() if k[1] >= oldest}
        newest: dict[str, int] = {}
        for n, t in self.clocks:
            if t < tick and n in self.live and n in self.latest_clock and t > newest.get(n, -1):
                newest[n] = t
        return {n: self.clocks[(n, t)] for n, t in newest.items()}

    def _status(self, final: bool) -> None:
        start = self.controller.last_window
        learner = self.controller.learner
        self.pub_status.put(Status(self.me, start.window if not final else start.window + 1, start.kind,
                                   learner.iteration, tuple(learner.theta.tolist()) if final else tuple(start.theta_estimate.tolist()),
                                   tuple(start.theta_run.tolist()), final, self.inbox.dropped, self.unrewarded).encode())

    def _halt(self, tick: int, err: RunCannotGoOn) -> None:
        """Tell the launcher and the world that the run cannot go on, then keep this module's
        token until the launcher's stop (or a detach, or HALT_WAIT_S): a module whose token went
        would be recorded as lost, where the in-process engine ends the run with the error alone."""
        log.error("the run cannot go on (told the launcher; waiting for its stop): %s", err)
        halt = Halt(self.me, tick, str(err)[:MAX_REASON_CHARS])
        Sender(self.session, keys.halt_key(self.robot, self.me)).put(halt.encode())
        self._wait_for(lambda: self.stopped, "the launcher's stop", HALT_WAIT_S)

    def _start_window(self) -> None:
        """Checkpoint (at each iteration's start), then report the window: a module killed
        between the two must not have told the launcher of an iteration it would resume before."""
        if self.checkpoint_path is not None and starts_iteration(self.controller.window):
            try:
                write_json_atomic(self.checkpoint_path,
                                  {"module": self.me, "seed": self.settings.seed, **self.controller.checkpoint()})
            except OSError as err:  # a full disk must not stop the gait: run on, without checkpoints
                log.error("cannot write the checkpoint %s (%s); going on without checkpoints, so a restart "
                          "starts afresh", self.checkpoint_path, err.strerror or err)
                with contextlib.suppress(OSError):  # not an older one to resume from, behind what it reported
                    self.checkpoint_path.unlink(missing_ok=True)
                self.checkpoint_path = None
        self._status(final=False)

    def step(self, tick: Tick) -> None:
        k = tick.tick
        self.next_tick = k + 1
        for n, since in self.link_since.items():
            if since is None:
                self.link_since[n] = k
        self.waits_end_s = time.monotonic() + max(self.args.reward_wait, self.args.deadline)
        reward = self._reward_for(k)
        if k >= self.n_ticks:
            self.controller.finish(k, reward)
            if self.controller.last_window is not None:  # else it ran no window to report (started at the end)
                self._status(final=True)
            self.stopped = True
            return
        new_window = self.controller.starts_window(k)
        out = self.controller.on_tick(k, self._neighbour_clocks(k), reward)
        self.pub_setpoints.put(SetPoints(self.me, k, out.setpoints_rad).encode())
        for n, pub in self.pub_clock.items():
            pub.put(ClockState(self.me, n, k, *out.clock).encode())
        if new_window:
            self._start_window()

    def run(self) -> None:
        while not self.stopped:
            self._pump(0.5)
            if self.run_unconfirmed and not self.stopped and not self._run_confirmed():
                continue
            if self.ticks and not self.stopped:  # stopped: also when detached, with the next tick already in
                pending, self.ticks = self.ticks, []
                last = self.controller.last_tick
                # A tick again (a duplicate on the way) is not run again.
                ahead = sorted({t.tick: t for t in pending if last is None or t.tick > last}.values(),
                               key=lambda t: t.tick)
                # In lockstep there is never more than one tick pending unless this module was
                # stopped or slow; then, as after a realtime backlog longer than a burst, it
                # catches up at once with the newest.
                burst = self.args.sync == "realtime" and len(ahead) <= REALTIME_BURST_MAX_TICKS
                for tick in ahead if burst else ahead[-1:]:
                    if self.stopped:
                        break
                    try:
                        self.step(tick)
                    except RunCannotGoOn as err:
                        self._halt(tick.tick, err)
                        raise
                newest = max(pending, key=lambda t: t.tick)
                if not ahead and newest.tick < last - 1:
                    # Run on, it would send set-points and checkpoints again once that world
                    # reached its tick, as a second process of this module in that run.
                    raise Unusable(f"tick {newest.tick} after tick {last}: the world is not the one this process ran "
                                   "with (a new run's, after its launcher was killed, or this module resumed a "
                                   "checkpoint of a later run); start the module with the command of the run that "
                                   "world serves")


def neighbours_of(plugged: Neighbours, me: str) -> list[str]:
    """The sorted ids of the modules plugged into module ``me``'s connectors, from the world's
    connector handshake; MessageError if it is another module's, or plugs ``me`` into itself."""
    if plugged.module != me:
        raise MessageError(f"it names the neighbours of {plugged.module}, not of {me}")
    if not plugged.attached:
        raise MessageError(f"it says {me} is not part of the robot")
    neighbours = sorted(set(plugged.connectors.values()))
    if me in neighbours:
        raise MessageError(f"it plugs {me} into itself")
    return neighbours


def check_written_by(checkpoint: dict, me: str, seed: int) -> None:
    """ValueError unless module ``me`` of a run with this ``seed`` wrote the checkpoint: another
    module's (a copied file) would draw that module's random stream, another run's its stream."""
    if (checkpoint["module"], checkpoint["seed"]) != (me, seed):
        raise ValueError(f"module {checkpoint['module']} of a run with seed {checkpoint['seed']} wrote it, where "
                         f"this is module {me} of a run with seed {seed}")


def read_checkpoint(path: Path) -> dict:
    """The checkpoint --resume continues from; ValueError naming the file if it is none."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"--resume: no checkpoint at {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"--resume: {path} cannot be read: {err}") from None
    except RecursionError:
        raise ValueError(f"--resume: {path} cannot be read: nested too deeply") from None
    try:
        missing = missing_keys(data, ("module", "seed", *CHECKPOINT_KEYS))  # module, seed: who wrote it
        if missing:
            raise ValueError(f"no {', '.join(missing)}")
        keys.check_id("module", data["module"])
        require_count("seed", data["seed"])
        check_checkpoint(data)
    except ValueError as err:
        raise ValueError(f"--resume: {path} is not a module checkpoint ({err})") from None
    return data


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    checkpoint = None
    try:  # before the session: a checkpoint directory or file that cannot serve
        if args.resume:  # first: a directory without one is not made
            if args.checkpoint_dir is None:
                raise ValueError("--resume needs --checkpoint-dir")
            checkpoint = read_checkpoint(args.checkpoint_dir / f"{args.module}.json")
        if args.checkpoint_dir is not None:
            make_directory(args.checkpoint_dir, "--checkpoint-dir")
    except ValueError as err:
        parser.error(str(err))
    configure_logging("module", args.module, args.verbose)
    return run_process(args, lambda session: ModuleProcess(args, session, checkpoint).run())


if __name__ == "__main__":
    sys.exit(main())
