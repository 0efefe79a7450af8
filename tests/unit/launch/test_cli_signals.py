"""`roombots run` stops at the first Ctrl-C or SIGTERM and ignores later ones until it is done."""

from __future__ import annotations

import os
import signal

import pytest

from launch.cli import stopped_by_the_first_signal


@pytest.mark.parametrize("first, second", [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGINT),
                                           (signal.SIGINT, signal.SIGTERM)])
def test_the_first_stop_signal_interrupts_and_later_ones_cannot_cut_the_clean_up_short(first, second):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    cleaned_up = False
    with stopped_by_the_first_signal():
        try:
            os.kill(os.getpid(), first)
            raise AssertionError("the first signal must interrupt")
        except KeyboardInterrupt:
            os.kill(os.getpid(), second)
            cleaned_up = True
    assert cleaned_up
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_a_first_stop_signal_while_a_finished_run_closes_its_files_cannot_cut_that_short(tmp_path, capsys, monkeypatch):
    """The run ran every tick: its summary and curve are written, and it is completed."""
    import json

    from launch import recorder
    from launch.cli import main
    from reward_broadcaster.core import RewardConfig

    close = recorder.RunRecorder.close

    def close_after_a_signal(self, *args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return close(self, *args, **kwargs)

    monkeypatch.setattr(recorder.RunRecorder, "close", close_after_a_signal)
    out = tmp_path / "run"
    code = main(["run", "--engine", "inproc", "--no-progress", "--duration", str(2 * RewardConfig.window_s),
                 "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    assert (out / "learning.png").exists()


def test_a_stop_while_the_run_writes_its_first_files_leaves_them_complete_with_a_summary(tmp_path, capsys,
                                                                                          monkeypatch):
    """Between config.json and the CSV headers there was no recorder yet to write a summary."""
    import json

    from launch import recorder
    from launch.cli import main
    from tests.integration.test_zenoh_engine import assert_valid_run

    line_file = recorder.LineFile.__init__

    def stopped_before_the_headers(self, path, header=""):
        if path.name == "rewards.csv":  # the first file after config.json
            os.kill(os.getpid(), signal.SIGTERM)
        line_file(self, path, header)

    monkeypatch.setattr(recorder.LineFile, "__init__", stopped_before_the_headers)
    out = tmp_path / "run"
    assert main(["run", "--engine", "inproc", "--no-progress", "--duration", "5", "--out", str(out)]) == 130
    assert "interrupted; results so far are in" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    assert_valid_run(out)


def test_a_stop_before_the_run_starts_ends_with_one_line(monkeypatch, capsys):
    """A Ctrl-C while the options are resolved (the robot's model is built): no traceback."""
    from launch import cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "config_from_args", interrupted)
    assert cli.main(["run", "--engine", "inproc", "--no-progress"]) == 130
    assert capsys.readouterr().err == "interrupted\n"


@pytest.mark.parametrize("made", [True, False])
def test_a_sweep_stopped_says_where_its_trials_are_only_if_it_made_the_directory(made, monkeypatch, capsys, tmp_path):
    """Stopped while it planned a large sweep, it pointed at a directory it never made."""
    import launch.experiments
    from launch import cli

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    out = tmp_path / "sweep"
    if made:
        out.mkdir()
    monkeypatch.setattr(launch.experiments, "run_experiment", interrupted)
    assert cli.main(["experiment", "morphology", "--no-progress", "--out", str(out)]) == 130
    assert capsys.readouterr().err == (f"interrupted; finished trials are kept in {out}, re-run the command to continue\n"
                                       if made else f"interrupted before any trial ran; {out} was not made\n")


def roombots_process(*args: str, env: dict[str, str] | None = None):
    """`python -m launch ARGS` in a process of its own, which dies with pytest."""
    import subprocess
    import sys

    from tests.integration.conftest import dies_with_pytest

    return subprocess.Popen([sys.executable, "-m", "launch", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=dies_with_pytest, env=env)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_while_the_command_line_still_loads_ends_it_in_one_line(sig, tmp_path):
    """MuJoCo's and Numba's imports take a second or more, before launch.cli can handle a
    signal: it used to print a traceback from deep inside one of them. Here MuJoCo's import
    never ends (a module of that name that waits), so the signal surely comes during it."""
    import os

    from tests.integration.conftest import wait_until_it_catches_sigterm

    (tmp_path / "mujoco.py").write_text("import time\nwhile True:\n    time.sleep(0.01)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))}
    command = roombots_process("run", "--duration", "5", "--engine", "inproc", "--no-progress", "--out",
                               str(tmp_path / "run"), env=env)
    wait_until_it_catches_sigterm(command.pid)
    command.send_signal(sig)
    out, err = command.communicate(timeout=60)
    assert command.returncode == 130 and err == "interrupted\n", err


def test_a_stop_signal_as_a_complete_run_prints_its_summary_is_ignored(tmp_path, capsys, monkeypatch):
    """The run's files are whole by then: it exited 130, "interrupted", a completed run (a CI
    run of the test below caught it there)."""
    from launch import cli
    from tests.in_process_cli import roombots_here

    print_closing_warnings = cli.print_closing_warnings
    signalled = []

    def signalled_while_printing(*args):
        os.kill(os.getpid(), signal.SIGTERM)
        signalled.append(True)
        print_closing_warnings(*args)

    monkeypatch.setattr(cli, "print_closing_warnings", signalled_while_printing)
    previous = signal.getsignal(signal.SIGTERM)
    try:
        code, err = roombots_here(capsys, "run", "--duration", "5", "--engine", "inproc", "--no-progress", "--out",
                                  str(tmp_path / "run"))
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert code == 0 and signalled == [True], err


SIGNALLED_AS_THE_RUN_RETURNS = """
import os, signal, sys
from launch import cli
from launch.entry import main

real_run = cli._run

def run_then_signalled(args, parser):
    code = real_run(args, parser)
    os.kill(os.getpid(), signal.SIGTERM)  # past the block that ignores signals, before the process ends
    return code

cli._run = run_then_signalled
sys.exit(main())
"""


def test_a_stop_signal_between_a_complete_run_and_the_process_s_exit_is_ignored(tmp_path):
    """The blocks around the summary line restored the stop handlers as they ended: a signal
    then exited a completed run 130, "interrupted" (stdout unbuffered, the summary line came
    first, and signals sent on seeing it came there)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", SIGNALLED_AS_THE_RUN_RETURNS, "run", "--duration", "5", "--engine",
                           "inproc", "--no-progress", "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "interrupted" not in done.stderr, done.stderr
    assert "online velocity" in done.stdout


def test_a_stop_signal_once_the_run_has_ended_leaves_its_exit_code_alone(tmp_path):
    """The summary line reaches a pipe as the interpreter exits (stdout is buffered there), and
    the interpreter then resets Python's own signal handlers: a signal then killed a completed
    run."""
    command = roombots_process("run", "--duration", "5", "--engine", "inproc", "--no-progress",
                               "--out", str(tmp_path / "run"))
    import time

    assert "online velocity" in command.stdout.readline()
    signals = 0
    while command.poll() is None:  # until it has exited, which takes some 0.3 s once stdout is flushed
        command.send_signal(signal.SIGTERM)
        signals += 1
        time.sleep(0.01)
    command.communicate(timeout=60)
    assert command.returncode == 0 and signals >= 1
