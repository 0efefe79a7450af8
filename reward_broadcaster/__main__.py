"""The reward broadcaster: ``python -m reward_broadcaster --robot R``.

Follows the robot's centre of mass in the world's pose messages and publishes the shared reward,
y = distance / T (the window's measured time), at the end of every window. This is the only global signal.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from bus import keys
from bus.runtime import (GONE, add_launcher_wait_argument, add_process_arguments, await_launcher, Inbox,
                         Unusable, configure_logging, is_stop, query, reading, run_process)
from bus.schema import MessageError, Pose, Reward, Settings
from bus.session import Sender
from bus.validate import require_count
from reward_broadcaster.core import RewardConfig, RewardMeter

log = logging.getLogger("reward_broadcaster")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m reward_broadcaster",
        description="Publish the robot's shared reward (centre-of-mass speed over each window) to every module.",
    )
    add_process_arguments(parser, waits_for="the world to answer")
    add_launcher_wait_argument(parser, "reward")
    return parser


def run(args: argparse.Namespace, session) -> None:
    inbox = Inbox()
    inbox.subscribe(session, keys.pose_key(args.robot))
    inbox.subscribe(session, keys.control_key(args.robot))
    settings = query(session, keys.settings_key(args.robot), Settings, args.startup_timeout)
    with reading("the world's settings"):
        spec = json.loads(settings.json_text)
        meter = RewardMeter(RewardConfig(**spec["reward"]), spec["controller"]["control_period_s"])
        require_count("n_ticks", spec["n_ticks"])
        disagreement = meter.windows_disagree(spec["controller"])
    if disagreement:
        raise Unusable(f"the world's settings: {disagreement}")
    publisher = Sender(session, keys.reward_key(args.robot))
    # A restarted broadcaster's first rewards must reach the launcher, which records them, not
    # only the modules, which learn from them; modules wait for rewards once its token is up.
    await_launcher(args, session)
    inbox.subscribe_liveliness(session, keys.liveliness_key(args.robot, "world", "world"))
    token = session.liveliness().declare_token(keys.liveliness_key(args.robot, "reward", "reward"))
    last_window = spec["n_ticks"] // meter.ticks_per_window - 1
    measured_last = False
    # After the last reward the broadcaster stays up until the world leaves: modules that see
    # its token vanish stop waiting for rewards, and the last one may still be on its way.
    # Before it, a world that is gone may come back (a flaky link to another host); one gone
    # for good is the launcher's to give up on, and its stop ends the broadcaster too.
    try:
        while True:
            item = inbox.get(0.5)
            if item is None:
                continue
            key, payload = item
            try:
                kind = keys.parse_key(key).kind
                if kind == "alive":
                    if payload == GONE and measured_last:
                        return
                    if payload == GONE:
                        log.warning("the world's liveliness token is gone before the last window; waiting")
                    continue
                if kind == "control":
                    if is_stop(payload):
                        return
                    continue
                pose = Pose.decode(payload)
                # A pose far out (a forged one: the world stops on diverging physics) can make a
                # window's reward infinite, which no Reward holds: the window is lost, the broadcaster goes on.
                measured = meter.on_tick(pose.tick, pose.com_xy)
                reward = None if measured is None else Reward(measured.window, measured.t_end_s, measured.reward_m_s,
                                                              inbox.dropped).encode()
            except (MessageError, ValueError) as err:
                inbox.drop(key, err)
                continue
            if reward is not None:
                publisher.put(reward)
                measured_last = measured.window >= last_window
    finally:
        token.undeclare()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging("reward", "", args.verbose)
    return run_process(args, lambda session: run(args, session))


if __name__ == "__main__":
    sys.exit(main())
