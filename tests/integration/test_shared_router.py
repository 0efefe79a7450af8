"""Robots that share a Zenoh router (`roombots router`, `run --router`) need names of their own."""

from __future__ import annotations

import json
import signal
import time

import pytest

import launch.distributed
from bus.session import free_tcp_port, loopback_endpoint
from tests.integration.conftest import PATIENT, REFERENCE_RUN
from tests.integration.test_external_world import TYPE1_MODULES, printed_commands
from tests.in_process_cli import roombots_here
from tests.integration.test_zenoh_engine import wait_for_rewards
from tests.shared import assert_same_run


def test_a_second_robot_of_one_name_on_a_router_is_refused_and_the_first_goes_on(roombots, tmp_path, capsys,
                                                                                  monkeypatch):
    """Both ran, took each other's messages for their own, and ended 'completed'. Refused, the
    second had set aside the earlier run in its --out and left a failed run there."""
    endpoint = loopback_endpoint(free_tcp_port())
    roombots.start("router", "--listen", endpoint)
    first_out = tmp_path / "first"
    first = roombots.start("run", "--engine", "zenoh", "--router", endpoint, "--duration", "600", "--no-progress",
                           "--out", str(first_out))
    wait_for_rewards(first_out, 1)
    earlier = tmp_path / "second"
    earlier.mkdir()
    (earlier / "config.json").write_text(json.dumps({"run": {}, "versions": {}}))  # an earlier run's, as far as --out goes
    second = roombots.run("run", "--engine", "zenoh", "--router", endpoint, "--duration", "10", "--no-progress",
                          "--out", str(earlier), timeout_s=120)
    assert second.returncode == 2, second.stderr
    assert second.stderr.strip().splitlines()[-1] == (
        f"roombots run: error: a robot named 'robot' already runs on the router {endpoint} (its launcher answers "
        "there): give this run a --name of its own")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["first", "second"]  # nothing set aside
    assert [p.name for p in earlier.iterdir()] == ["config.json"]  # nothing of it started there
    # One started at the moment the first did gets past that check: the launcher asks again once up.
    monkeypatch.setattr(launch.distributed, "router_refusal", lambda options: None)
    code, err = roombots_here(capsys, "run", "--engine", "zenoh", "--router", endpoint, "--duration", "10",
                              "--no-progress", "--out", str(tmp_path / "third"))
    assert code == 1 and "error: a robot named 'robot' already runs on the router" in err, err
    assert not (tmp_path / "third" / "logs" / "world.log").exists()
    assert first.poll() is None  # the refused run's stop did not reach it
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=60)
    summary = json.loads((first_out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["module_faults"] == summary["launcher_dropped_messages"] == 0
    assert set(summary["module_dropped_messages"].values()) == {0}


def test_a_run_whose_router_does_not_answer_ends_before_its_out_dir_is_made(tmp_path, capsys, monkeypatch):
    """Its launcher retries for 30 s (a router started a moment later), 1 s here."""
    import functools

    from bus.session import open_retrying

    monkeypatch.setattr(launch.distributed, "open_retrying", functools.partial(open_retrying, retry_s=1.0))
    endpoint = loopback_endpoint(free_tcp_port())
    code, err = roombots_here(capsys, "run", "--engine", "zenoh", "--router", endpoint, "--duration", "10",
                              "--no-progress", "--out", str(tmp_path / "run"))
    assert code == 1
    assert err.strip().splitlines()[-1].startswith(f"error: cannot open a Zenoh session to {endpoint}: "), err
    assert "is a Zenoh router (roombots router) listening there?" in err and not (tmp_path / "run").exists()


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


def wait_for_line(path, text: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not (path.exists() and text in path.read_text()):
        assert time.monotonic() < deadline, f"no {text!r} in {path} within {timeout_s} s"
        time.sleep(0.1)


@pytest.mark.parametrize("ticked", [True, False], ids=["mid-run", "before-tick-0"])
def test_modules_left_running_by_a_killed_launcher_stay_out_of_the_next_run(roombots, by_hand, reference_run,
                                                                            tmp_path, ticked):
    """Modules started by hand outlive their launcher (SIGKILL takes its world with it) and keep
    their tokens on the router. The next run's world took them for its own modules, started at
    once and locked all five at tick 0; once its ticks passed theirs, the old processes sent
    set-points again and wrote their checkpoints into the new run's directory. (Ticks going
    back tell them too, but only from tick 2 of their run on: the served settings' run does.)"""
    endpoint = loopback_endpoint(free_tcp_port())
    roombots.start("router", "--listen", endpoint)

    def launch(out, *args):
        launcher = roombots.start("run", "--engine", "zenoh", "--router", endpoint, "--external-modules",
                                  "--out", str(out), "--no-progress", *args, *PATIENT)
        commands = printed_commands(launcher, "python3 -m ", len(TYPE1_MODULES))
        return launcher, {argv[argv.index("--module") + 1]: argv for argv in commands}

    assert REFERENCE_RUN == ("--robot", "type1", "--duration", "10", "--seed", "5")
    killed, commands = launch(tmp_path / "killed", "--robot", "type1", "--duration", "600", "--seed", "5")
    if not ticked:  # the world waits for right: the others have run no tick
        del commands["right"]
    stale = {module: by_hand(argv, tmp_path / f"stale-{module}.log") for module, argv in commands.items()}
    if ticked:
        wait_for_rewards(tmp_path / "killed", 2)
    for module in stale:
        wait_for_line(tmp_path / f"stale-{module}.log", "-> neighbours")
    killed.kill()
    out = tmp_path / "next"
    launcher, commands = launch(out, *REFERENCE_RUN)
    for module, argv in commands.items():
        by_hand(argv, tmp_path / f"{module}.log")
    _, err = launcher.communicate(timeout=240)
    assert launcher.returncode == 0, err
    assert_same_run(out, reference_run)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_dropped_messages"] == summary["launcher_dropped_messages"] == 0
    for module, process in stale.items():
        assert process.wait(timeout=30) == 2, module
        assert "the world that came up serves another run" in (tmp_path / f"stale-{module}.log").read_text()
