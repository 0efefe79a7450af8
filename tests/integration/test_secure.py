"""Secure mode: a router with user/password authentication and access control."""

from __future__ import annotations

import contextlib
import json
import time

import pytest
import zenoh

from bus import keys
from bus.schema import SetPoints, Tick
from bus.session import free_tcp_port, loopback_endpoint, zenoh_config
from tests.integration.conftest import PATIENT, repeat_while_running
from tests.integration.test_zenoh_engine import wait_for_rewards
from tests.shared import assert_same_run


def client(endpoint: str, user: str, password: str) -> zenoh.Session:
    config = zenoh_config(connect=[endpoint], mode="client")
    config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(config)


def credentials(out, name: str) -> tuple[str, str]:
    usrpwd = json.loads((out / "secure" / f"{name}.json5").read_text())["transport"]["auth"]["usrpwd"]
    return usrpwd["user"], usrpwd["password"]


@pytest.mark.slow
def test_secure_run_refuses_strangers_and_forged_set_points_and_changes_nothing(roombots, tmp_path):
    reference = tmp_path / "reference"
    done = roombots.run("run", "--engine", "inproc", "--duration", "30", "--seed", "2", "--out", str(reference),
                        "--no-progress")
    assert done.returncode == 0, done.stderr

    # --secure-listen is where modules on other hosts connect: here a second loopback address
    out, port, other_host_endpoint = tmp_path / "secure", free_tcp_port(), f"tcp/127.0.0.2:{free_tcp_port()}"
    endpoint = loopback_endpoint(port)
    launcher = roombots.start("run", "--engine", "zenoh", "--secure", "--duration", "30", "--seed", "2",
                              "--out", str(out), "--no-progress", "--zenoh-port", str(port),
                              "--secure-listen", other_host_endpoint, *PATIENT)
    wait_for_rewards(out, 1)
    with contextlib.ExitStack() as sessions:  # each closed, whatever fails

        def opened(*args) -> zenoh.Session:
            return sessions.enter_context(contextlib.closing(client(*args)))

        with pytest.raises(zenoh.ZError):
            opened(endpoint, "module-left", "not-the-password")
        with pytest.raises(zenoh.ZError):
            opened(other_host_endpoint, "intruder", "intruder")

        left = opened(other_host_endpoint, *credentials(out, "module-left"))
        world_token = []  # a module watches it, to warn when the world goes
        left.liveliness().declare_subscriber(keys.liveliness_key("robot", "world", "world"),
                                             lambda s: world_token.append(s.kind), history=True)
        watcher = opened(endpoint, *credentials(out, "launcher"))
        forged_seen, ticks = [], [0]
        watcher.declare_subscriber(keys.setpoints_key("robot", "front"),
                                   lambda s: forged_seen.append(SetPoints.decode(s.payload.to_bytes()).angles_rad))
        watcher.declare_subscriber(keys.tick_key("robot"),
                                   lambda s: ticks.append(Tick.decode(s.payload.to_bytes()).tick))
        forged_key = left.declare_keyexpr(keys.setpoints_key("robot", "front"))
        forged = []

        def forge():  # for the tick the world waits for: let through, the world would take them
            left.put(forged_key, SetPoints("front", ticks[-1], (3.0, 3.0, 3.0)).encode())
            forged.append(ticks[-1])

        try:
            err = repeat_while_running(launcher, forge, period_s=0.01)
        finally:
            time.sleep(0.2)  # the last samples' callbacks, before the sessions close
    assert launcher.returncode == 0, err
    assert world_token[:1] == [zenoh.SampleKind.PUT], "the module's access rules let it see the world's token"
    assert len(set(forged)) > 10, "set-points were forged for the ticks of the run"
    assert forged_seen, "the watcher must see front's real set-points"
    assert (3.0, 3.0, 3.0) not in forged_seen, "a module must not publish on another module's key"
    assert_same_run(out, reference)
