"""`roombots run --external-world`: the launcher starts no world and waits for one started by
hand (a simulator elsewhere, or the hardware process of real modules), with the command it
prints. Such a world reproduces the in-process run, and one that serves other settings or
goes away ends the run with an error."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.conftest import wait_until_gone
from tests.integration.test_zenoh_engine import assert_valid_run, wait_for_rewards

WAITING = "waiting for the world: python -m "


def start_launcher(roombots, out: Path, *args: str) -> tuple[subprocess.Popen, list[str]]:
    """Start `roombots run --external-world`; return it and the world command it prints."""
    launcher = roombots.start("run", "--engine", "zenoh", "--external-world", "--out", str(out), "--no-progress", *args)
    for line in launcher.stderr:
        if WAITING in line:
            return launcher, shlex.split(line.split(WAITING, 1)[1])
    raise AssertionError(f"the launcher exited with {launcher.wait()} without printing the world's command")


@pytest.fixture
def by_hand():
    """Processes a test starts itself, killed at teardown."""
    procs: list[subprocess.Popen] = []

    def start(argv: list[str], log: Path) -> subprocess.Popen:
        with open(log, "w") as stream:
            procs.append(subprocess.Popen([sys.executable, "-m", *argv], stdout=stream, stderr=subprocess.STDOUT))
        return procs[-1]

    try:
        yield start
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()


def test_a_world_started_by_hand_reproduces_the_in_process_run(roombots, by_hand, tmp_path):
    reference = tmp_path / "reference"
    done = roombots.run("run", "--engine", "inproc", "--duration", "20", "--seed", "5", "--out", str(reference),
                        "--no-progress")
    assert done.returncode == 0, done.stderr
    out = tmp_path / "external"
    launcher, world_argv = start_launcher(roombots, out, "--duration", "20", "--seed", "5")
    assert world_argv[0] == "world_sim" and str(out / "world.json") in world_argv
    world = by_hand(world_argv, tmp_path / "world.log")
    _, err = launcher.communicate(timeout=240)
    assert launcher.returncode == 0, err + (tmp_path / "world.log").read_text()
    assert world.wait(timeout=30) == 0
    for name in ("rewards.csv", "theta.csv", "events.jsonl"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert wait_until_gone(launcher.pid, 5) == []


def test_a_world_serving_other_settings_is_refused(roombots, by_hand, tmp_path):
    out = tmp_path / "external"
    launcher, world_argv = start_launcher(roombots, out, "--duration", "20")
    other = json.loads((out / "world.json").read_text())
    other["n_ticks"] = other["serve"]["n_ticks"] = 10
    other_path = tmp_path / "other.json"
    other_path.write_text(json.dumps(other))
    by_hand([str(other_path) if arg == str(out / "world.json") else arg for arg in world_argv], tmp_path / "world.log")
    _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 1
    assert f"the world serves other settings than this run's; start it with --run-config {out / 'world.json'}" in err
    assert wait_until_gone(launcher.pid, 5) == []


def test_a_world_that_goes_away_ends_the_run_and_keeps_its_results(roombots, by_hand, tmp_path):
    out = tmp_path / "external"
    launcher, world_argv = start_launcher(roombots, out, "--duration", "2000")
    world = by_hand(world_argv, tmp_path / "world.log")
    wait_for_rewards(out, 4)
    world.kill()
    _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 1
    assert "the world's liveliness token is gone before the run completed; results up to then are kept" in err
    assert wait_until_gone(launcher.pid, 5) == []
    summary = assert_valid_run(out)
    assert summary["windows"] >= 4
