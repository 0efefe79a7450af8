"""Garbage on every key of a running robot is dropped and counted, and changes nothing; nor do
liveliness tokens of strangers that come and go."""

from __future__ import annotations

import math

import msgpack
import zenoh

from bus import keys
from bus.schema import SCHEMA_VERSION, ClockState, SetPoints
from bus.session import free_tcp_port, loopback_endpoint, zenoh_config
from tests.integration.conftest import repeat_while_running
from tests.integration.test_zenoh_engine import assert_valid_run, wait_for_rewards
from tests.shared import assert_same_run

ROBOT = "robot"
MODULES = ("spine", "front", "hind", "left", "right")


def garbage() -> list[tuple[str, bytes]]:
    """(key, payload) pairs that every receiver must drop."""
    junk = [b"", b"\xc1not msgpack", msgpack.packb([1, 2, 3]), msgpack.packb({"v": SCHEMA_VERSION + 1, "type": "tick"}),
            b"\x00" * 100_000]
    keyed = [keys.tick_key(ROBOT), keys.pose_key(ROBOT), keys.reward_key(ROBOT), keys.control_key(ROBOT),
             keys.event_key(ROBOT), *(keys.setpoints_key(ROBOT, m) for m in MODULES),
             *(keys.status_key(ROBOT, m) for m in MODULES),
             *(keys.clock_link_key(ROBOT, m, "spine") for m in MODULES[1:]),
             *(keys.clock_link_key(ROBOT, "spine", m) for m in MODULES[1:])]
    pairs = [(key, payload) for key in keyed for payload in junk]
    nan_clock = msgpack.packb({"v": SCHEMA_VERSION, "type": "clock", "s": "front", "r": "spine", "k": 3,
                               "x": math.nan, "y": 0.0})
    pairs += [
        (keys.clock_link_key(ROBOT, "front", "spine"), nan_clock),
        (keys.tick_key(ROBOT), msgpack.packb({"v": SCHEMA_VERSION, "type": "tick", "k": "three", "t": 0.0})),
        # a module that is not a neighbour, and a sender that does not match its key
        (keys.clock_link_key(ROBOT, "front", "hind"), ClockState("front", "hind", 5, 1.0, 0.0).encode()),
        (keys.clock_link_key(ROBOT, "left", "spine"), ClockState("right", "spine", 5, 1.0, 0.0).encode()),
        # set-points on another module's key, and for a module that does not exist
        (keys.setpoints_key(ROBOT, "left"), SetPoints("front", 5, (3.0, 3.0, 3.0)).encode()),
        (keys.setpoints_key(ROBOT, "ghost"), SetPoints("ghost", 5, (3.0, 3.0, 3.0)).encode()),
    ]
    return pairs


def test_garbage_on_every_key_changes_nothing(roombots, tmp_path):
    reference = tmp_path / "reference"
    done = roombots.run("run", "--engine", "inproc", "--duration", "30", "--seed", "4", "--out", str(reference),
                        "--no-progress")
    assert done.returncode == 0, done.stderr

    out, port = tmp_path / "attacked", free_tcp_port()
    launcher = roombots.start("run", "--engine", "zenoh", "--duration", "30", "--seed", "4", "--out", str(out),
                              "--no-progress", "--zenoh-port", str(port))
    wait_for_rewards(out, 1)
    session = zenoh.open(zenoh_config(connect=[loopback_endpoint(port)]))
    sent = 0

    def attack():
        nonlocal sent
        for key, payload in garbage():
            session.put(key, payload)
            sent += 1
        # Processes that come and go beside the robot's own: no one may take their leaving for the
        # world's, the broadcaster's or a module's.
        for role in ("world", "reward", "module"):
            session.liveliness().declare_token(keys.liveliness_key(ROBOT, role, "stray")).undeclare()

    try:
        err = repeat_while_running(launcher, attack, period_s=0.05, timeout_s=240)
    finally:
        session.close()
    assert launcher.returncode == 0, err
    assert sent > 1000
    summary = assert_valid_run(out)
    assert_same_run(out, reference)
    assert summary["world_dropped_messages"] > 0
    dropped = summary["module_dropped_messages"]
    assert sorted(dropped) == sorted(MODULES) and all(count > 0 for count in dropped.values()), dropped
    assert summary["launcher_dropped_messages"] > 0
    assert summary["broadcaster_dropped_messages"] > 0
