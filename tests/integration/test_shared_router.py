"""Robots that share a Zenoh router (`roombots router`, `run --router`) need names of their own."""

from __future__ import annotations

import json
import signal

from bus.session import free_tcp_port, loopback_endpoint
from tests.integration.test_zenoh_engine import wait_for_rewards


def test_a_second_robot_of_one_name_on_a_router_is_refused_and_the_first_goes_on(roombots, tmp_path):
    """Both ran, took each other's messages for their own, and ended 'completed'."""
    endpoint = loopback_endpoint(free_tcp_port())
    roombots.start("router", "--listen", endpoint)
    first_out = tmp_path / "first"
    first = roombots.start("run", "--engine", "zenoh", "--router", endpoint, "--duration", "600", "--no-progress",
                           "--out", str(first_out))
    wait_for_rewards(first_out, 1)
    second = roombots.run("run", "--engine", "zenoh", "--router", endpoint, "--duration", "10", "--no-progress",
                          "--out", str(tmp_path / "second"), timeout_s=120)
    assert second.returncode == 1, second.stderr
    assert (f"a robot named 'robot' already runs on the router {endpoint} (its launcher answers there): give this "
            "run a --name of its own") in second.stderr
    assert not (tmp_path / "second" / "logs" / "world.log").exists()  # nothing of it started
    assert first.poll() is None  # the refused run's stop did not reach it
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=60)
    summary = json.loads((first_out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["module_faults"] == summary["launcher_dropped_messages"] == 0
    assert set(summary["module_dropped_messages"].values()) == {0}


def test_a_run_whose_router_dies_ends_with_the_router_named_and_what_ran_kept(roombots, tmp_path):
    """Every process waited for ever: the world, cut off, locked every module as lost and
    waited for messages that could not come, and the launcher with it."""
    endpoint = loopback_endpoint(free_tcp_port())
    router = roombots.start("router", "--listen", endpoint)
    out = tmp_path / "run"
    run = roombots.start("run", "--engine", "zenoh", "--router", endpoint, "--duration", "600", "--no-progress",
                         "--out", str(out))
    wait_for_rewards(out, 2)
    router.kill()
    _, stderr = run.communicate(timeout=60)
    assert run.returncode == 1, stderr
    assert (f"before the run completed, the launcher lost its link to the router {endpoint}; results up to then "
            f"are kept in {out}") in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["iterations"] >= 1
