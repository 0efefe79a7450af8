"""The reward broadcaster on its own, over real Zenoh, against a world the test plays: a world
whose liveliness token goes and comes back before the last window is waited for (a flaky link
to another host), and once the last reward is out the world's leaving ends the broadcaster."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import zenoh

from bus import keys
from bus.schema import Pose, Reward, Settings
from bus.session import free_tcp_port, loopback_endpoint, zenoh_config

ROBOT = "robot"
CONTROL_PERIOD_S = 0.02
TICKS_PER_WINDOW = 5
WINDOWS = 4
SERVED = {"controller": {"control_period_s": CONTROL_PERIOD_S},
          "reward": {"window_s": TICKS_PER_WINDOW * CONTROL_PERIOD_S, "settle_s": 0.0},
          "n_ticks": WINDOWS * TICKS_PER_WINDOW}


def wait_for(condition, what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {timeout_s} s")
        time.sleep(0.05)


def test_a_world_gone_for_a_moment_is_waited_for_and_its_leaving_at_the_end_ends_the_broadcaster():
    port = free_tcp_port()
    session = zenoh.open(zenoh_config(listen=[loopback_endpoint(port)]))
    broadcaster = None
    try:
        settings = keys.settings_key(ROBOT)
        queryable = session.declare_queryable(settings, lambda q: q.reply(settings, Settings(json.dumps(SERVED)).encode()))
        rewards: list[Reward] = []
        subscriber = session.declare_subscriber(keys.reward_key(ROBOT),
                                                lambda sample: rewards.append(Reward.decode(sample.payload.to_bytes())))
        world_token = session.liveliness().declare_token(keys.liveliness_key(ROBOT, "world", "world"))
        broadcaster = subprocess.Popen([sys.executable, "-m", "reward_broadcaster", "--robot", ROBOT, "--connect",
                                        loopback_endpoint(port), "--no-scouting", "--startup-timeout", "20"],
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        output: list[str] = []
        threading.Thread(target=lambda: output.extend(broadcaster.stdout), daemon=True).start()
        alive = keys.liveliness_key(ROBOT, "reward", "reward")
        wait_for(lambda: any(True for _ in session.liveliness().get(alive, timeout=0.5)), "broadcaster token")

        def walk(ticks: range) -> None:  # the centre of mass moves 1 cm a tick along x
            for tick in ticks:
                session.put(keys.pose_key(ROBOT), Pose(tick, tick * CONTROL_PERIOD_S, (0.01 * tick, 0.0)).encode())

        half = WINDOWS // 2 * TICKS_PER_WINDOW
        walk(range(half + 1))
        wait_for(lambda: len(rewards) == WINDOWS // 2, "rewards of the first half")
        world_token.undeclare()
        wait_for(lambda: any("token is gone before the last window; waiting" in line for line in output),
                 "word that the broadcaster saw the world go")
        assert broadcaster.poll() is None, "".join(output)
        world_token = session.liveliness().declare_token(keys.liveliness_key(ROBOT, "world", "world"))
        walk(range(half + 1, SERVED["n_ticks"] + 1))
        wait_for(lambda: len(rewards) == WINDOWS, "rewards of the second half")
        assert [r.window for r in rewards] == list(range(WINDOWS))
        assert all(abs(r.reward_m_s - 0.01 / CONTROL_PERIOD_S) < 1e-9 for r in rewards)
        world_token.undeclare()
        assert broadcaster.wait(timeout=20) == 0
        subscriber.undeclare()
        queryable.undeclare()
    finally:
        if broadcaster is not None and broadcaster.poll() is None:
            broadcaster.kill()
            broadcaster.wait()
        session.close()
