"""Processes started by hand with the commands the launcher prints: `roombots run
--external-world` starts no world and waits for one (a simulator elsewhere, or the hardware
process of real modules), `--external-modules` no modules. Such processes reproduce the
in-process run, and a world that serves other settings or goes away ends the run with an
error."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path


from tests.integration.conftest import PATIENT, REFERENCE_RUN, launched_by, wait_until_gone
from tests.integration.test_zenoh_engine import assert_valid_run, wait_for_rewards
from tests.shared import assert_same_run

WAITING = "waiting for the world: python3 -m "
TYPE1_MODULES = ("spine", "front", "hind", "left", "right")


def printed_commands(launcher: subprocess.Popen, prefix: str, count: int, read: list[str] | None = None
                     ) -> list[list[str]]:
    """The first ``count`` commands the launcher logs after ``prefix``, as argument lists;
    ``read`` gets every line read up to the last of them."""
    commands = []
    for line in launcher.stderr:
        if read is not None:
            read.append(line)
        if prefix in line:
            commands.append(shlex.split(line.split(prefix, 1)[1]))
            if len(commands) == count:
                return commands
    raise AssertionError(f"the launcher exited with {launcher.wait()} after printing {len(commands)} of "
                         f"{count} commands")


def command_line(pid: int) -> list[bytes]:
    """A process's arguments ([] for one that has exited since it was listed)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except (FileNotFoundError, ProcessLookupError):
        return []


def start_launcher(roombots, out: Path, *args: str) -> tuple[subprocess.Popen, list[str]]:
    """Start `roombots run --external-world`; return it and the world command it prints."""
    launcher = roombots.start("run", "--engine", "zenoh", "--external-world", "--out", str(out), "--no-progress", *args)
    return launcher, printed_commands(launcher, WAITING, 1)[0]


def test_a_world_started_by_hand_reproduces_the_in_process_run(roombots, by_hand, reference_run, tmp_path):
    out = tmp_path / "external"
    launcher, world_argv = start_launcher(roombots, out, *REFERENCE_RUN, *PATIENT)
    assert world_argv[0] == "world_sim" and str(out / "world.json") in world_argv
    assert world_argv[world_argv.index("--deadline") + 1] == "60.0", "the printed command keeps --step-deadline"
    assert (out / "by-hand.txt").read_text() == f"python3 -m {shlex.join(world_argv)}\n"
    world = by_hand(world_argv, tmp_path / "world.log")
    _, err = launcher.communicate(timeout=240)
    assert launcher.returncode == 0, err + (tmp_path / "world.log").read_text()
    assert world.wait(timeout=30) == 0
    assert_same_run(out, reference_run)
    assert wait_until_gone(launcher.pid) == []


def test_modules_started_with_the_printed_commands_reproduce_the_in_process_run(roombots, by_hand, reference_run,
                                                                                tmp_path):
    out = tmp_path / "external"
    launcher = roombots.start("run", "--engine", "zenoh", "--external-modules", *REFERENCE_RUN,
                              "--out", str(out), "--no-progress", *PATIENT)
    read: list[str] = []
    commands = {argv[argv.index("--module") + 1]: argv
                for argv in printed_commands(launcher, "python3 -m ", len(TYPE1_MODULES), read)}
    assert any("the module commands below connect to this host's loopback port" in line for line in read)
    assert sorted(commands) == sorted(TYPE1_MODULES)
    assert (out / "by-hand.txt").read_text().splitlines() == [
        "# the module commands below connect to this host's loopback port: for modules on other hosts, run with "
        "--router, or --secure --secure-listen",
        *(f"python3 -m {shlex.join(argv)}" for argv in commands.values())]  # in printed order
    assert {argv[argv.index("--deadline") + 1] for argv in commands.values()} == {"30.0"}, "half the world's"
    assert {argv[argv.index("--reward-wait") + 1] for argv in commands.values()} == {"45.0"}, "3/4 of the world's"
    started = [command_line(pid) for pid in launched_by(launcher.pid)]
    assert any(started) and not [argv for argv in started if b"module_agent" in argv], "it starts no module of its own"
    # A module the robot does not have is told so by the world, and changes nothing.
    stranger = subprocess.run([sys.executable, "-m", *[("nosuch" if a == "front" else a) for a in commands["front"]],
                               "--startup-timeout", "30"], capture_output=True, text=True, timeout=60)
    assert stranger.returncode == 1
    assert "the robot has no module nosuch (modules: front, hind, left, right, spine)" in stranger.stderr
    # A command of another run (an earlier launch's, still waiting) is refused by the run it names.
    run = commands["front"][commands["front"].index("--run") + 1]
    assert run == json.loads((out / "world.json").read_text())["serve"]["run"]
    elsewhere = subprocess.run([sys.executable, "-m", *[("0123456789abcdef" if a == run else a) for a in commands["front"]]],
                               capture_output=True, text=True, timeout=60)
    assert elsewhere.returncode == 2
    assert f"the world serves another run ({run}) than this module's command is for (0123456789abcdef)" in elsewhere.stderr
    for module, argv in commands.items():
        assert argv[0] == "module_agent"
        by_hand(argv, tmp_path / f"{module}.log")
    _, err = launcher.communicate(timeout=240)
    assert launcher.returncode == 0, err
    assert_same_run(out, reference_run)
    assert sorted(path.stem for path in (out / "checkpoints").glob("*.json")) == sorted(TYPE1_MODULES)
    assert wait_until_gone(launcher.pid) == []


def test_secure_modules_started_with_the_printed_commands_connect_where_the_router_listens_for_other_hosts(
        roombots, by_hand, reference_run, tmp_path):
    """Under --secure-listen the printed commands connect there (here a second loopback
    address stands for this host's), with their own credentials, not to the loopback port."""
    from bus.session import free_tcp_port

    out, other_host_endpoint = tmp_path / "external", f"tcp/127.0.0.2:{free_tcp_port()}"
    launcher = roombots.start("run", "--engine", "zenoh", "--external-modules", "--secure", "--secure-listen",
                              other_host_endpoint, *REFERENCE_RUN, "--out", str(out), "--no-progress")
    read: list[str] = []
    for argv in printed_commands(launcher, "python3 -m ", len(TYPE1_MODULES), read):
        module = argv[argv.index("--module") + 1]
        assert argv[argv.index("--connect") + 1] == other_host_endpoint
        assert argv[argv.index("--zenoh-config") + 1] == str(out / "secure" / f"module-{module}.json5")
        by_hand(argv, tmp_path / f"{module}.log")
    assert not any("connect to this host's loopback port" in line for line in read), "they connect elsewhere"
    _, err = launcher.communicate(timeout=240)
    assert launcher.returncode == 0, err
    assert_same_run(out, reference_run)
    assert wait_until_gone(launcher.pid) == []


def test_a_world_serving_other_settings_is_refused(roombots, by_hand, tmp_path):
    out = tmp_path / "external"
    launcher, world_argv = start_launcher(roombots, out, "--duration", "20")
    other = json.loads((out / "world.json").read_text())
    other["n_ticks"] = other["serve"]["n_ticks"] = 10
    other["serve"]["run"] = "0123456789abcdef"  # a world.json of another run
    other_path = tmp_path / "other.json"
    other_path.write_text(json.dumps(other))
    world = by_hand([str(other_path) if arg == str(out / "world.json") else arg for arg in world_argv],
                    tmp_path / "world.log")
    _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 1
    refusal = (f"the world serves other settings than this run's (n_ticks, run differ); start it with --run-config "
               f"{out / 'world.json'}")
    assert refusal in err
    assert wait_until_gone(launcher.pid) == []
    world.wait(timeout=30)  # and the world says why, to whoever started it
    assert f"ERROR world bus.runtime: the launcher gave the run up: {refusal}" in (tmp_path / "world.log").read_text()


def test_a_world_that_goes_away_ends_the_run_and_keeps_its_results(roombots, by_hand, tmp_path):
    out = tmp_path / "external"
    launcher, world_argv = start_launcher(roombots, out, "--duration", "2000")
    world = by_hand(world_argv, tmp_path / "world.log")
    wait_for_rewards(out, 4)
    world.kill()
    _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 1
    assert "before the run completed, the world's liveliness token is gone; results up to then are kept" in err
    assert wait_until_gone(launcher.pid) == []
    summary = assert_valid_run(out)
    assert summary["windows"] >= 4
