"""The reward broadcaster on its own, over real Zenoh, against a world the test plays: a world
whose liveliness token goes and comes back before the last window is waited for (a flaky link
to another host), and once the last reward is out the world's leaving ends the broadcaster."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import pytest
import zenoh

from bus import keys
from bus.schema import Pose, Reward, Settings
from bus.session import free_tcp_port, loopback_endpoint, zenoh_config
from tests.integration.conftest import dies_with_pytest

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


@contextmanager
def broadcaster_of_a_played_world():
    """A broadcaster process connected to a session that plays its world: it serves SERVED and
    holds the world's token. Yields (session, world token, rewards received, the broadcaster's
    output lines, the broadcaster); kills the broadcaster if it is still running at the end."""
    port = free_tcp_port()
    session = zenoh.open(zenoh_config(listen=[loopback_endpoint(port)]))
    broadcaster = None
    try:
        settings = keys.settings_key(ROBOT)
        session.declare_queryable(settings, lambda q: q.reply(settings, Settings(json.dumps(SERVED)).encode()))
        rewards: list[Reward] = []
        session.declare_subscriber(keys.reward_key(ROBOT),
                                   lambda sample: rewards.append(Reward.decode(sample.payload.to_bytes())))
        world_token = session.liveliness().declare_token(keys.liveliness_key(ROBOT, "world", "world"))
        broadcaster = subprocess.Popen([sys.executable, "-m", "reward_broadcaster", "--robot", ROBOT, "--connect",
                                        loopback_endpoint(port), "--no-scouting", "--startup-timeout", "20"],
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                       preexec_fn=dies_with_pytest)
        output: list[str] = []
        threading.Thread(target=lambda: output.extend(broadcaster.stdout), daemon=True).start()
        alive = keys.liveliness_key(ROBOT, "reward", "reward")
        wait_for(lambda: any(True for _ in session.liveliness().get(alive, timeout=0.5)), "broadcaster token")
        yield session, world_token, rewards, output, broadcaster
    finally:
        if broadcaster is not None and broadcaster.poll() is None:
            broadcaster.kill()
            broadcaster.wait()
        session.close()


def walk(session: zenoh.Session, ticks: range, x_m=lambda tick: 0.01 * tick) -> None:
    """The world's poses at these ticks: by default the centre of mass moves 1 cm a tick along x."""
    for tick in ticks:
        session.put(keys.pose_key(ROBOT), Pose(tick, tick * CONTROL_PERIOD_S, (x_m(tick), 0.0)).encode())


def test_a_world_gone_for_a_moment_is_waited_for_and_its_leaving_at_the_end_ends_the_broadcaster():
    with broadcaster_of_a_played_world() as (session, world_token, rewards, output, broadcaster):
        half = WINDOWS // 2 * TICKS_PER_WINDOW
        walk(session, range(half + 1))
        wait_for(lambda: len(rewards) == WINDOWS // 2, "rewards of the first half")
        world_token.undeclare()
        wait_for(lambda: any("token is gone before the last window; waiting" in line for line in output),
                 "word that the broadcaster saw the world go")
        assert broadcaster.poll() is None, "".join(output)
        world_token = session.liveliness().declare_token(keys.liveliness_key(ROBOT, "world", "world"))
        walk(session, range(half + 1, SERVED["n_ticks"] + 1))
        wait_for(lambda: len(rewards) == WINDOWS, "rewards of the second half")
        assert [r.window for r in rewards] == list(range(WINDOWS))
        assert all(abs(r.reward_m_s - 0.01 / CONTROL_PERIOD_S) < 1e-9 for r in rewards)
        world_token.undeclare()
        assert broadcaster.wait(timeout=20) == 0


@pytest.mark.parametrize("far_m", [1e200, 1e308])
def test_windows_whose_displacement_overflows_are_dropped_and_the_broadcaster_goes_on(far_m):
    """The windows' boundaries at ticks 5 and 10 are at −far_m and +far_m: the displacement of
    each of the windows 0–2 overflows, squared (1e200) or over the window's time (1e308)."""
    with broadcaster_of_a_played_world() as (session, world_token, rewards, output, broadcaster):
        far = {TICKS_PER_WINDOW: -far_m, 2 * TICKS_PER_WINDOW: far_m}
        walk(session, range(SERVED["n_ticks"] + 1), lambda tick: far.get(tick, 0.01 * tick))
        wait_for(lambda: rewards, "the last window's reward")
        assert broadcaster.poll() is None, "".join(output)
        assert [(r.window, r.dropped) for r in rewards] == [(WINDOWS - 1, 3)]
        assert abs(rewards[0].reward_m_s - 0.01 / CONTROL_PERIOD_S) < 1e-9
        world_token.undeclare()
        assert broadcaster.wait(timeout=20) == 0
