"""bus.runtime helpers, and the exit code of a process shell (run in a subprocess of its own)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from bus.runtime import write_json_atomic
from tests.shared import running


def test_an_atomic_write_that_fails_reports_its_own_error(tmp_path):
    """Where the file cannot be written, the error is the write's, not the clean-up's."""
    (tmp_path / "a-file").write_text("")
    with pytest.raises(NotADirectoryError) as failed:
        write_json_atomic(tmp_path / "a-file" / "front.json", {"window": 2})
    assert failed.value.filename.endswith(".partial.json")
    assert failed.value.__context__ is None, "no second error while cleaning up"


def test_an_atomic_write_leaves_the_whole_file_only(tmp_path):
    write_json_atomic(tmp_path / "front.json", {"window": 2})
    assert [p.name for p in tmp_path.iterdir()] == ["front.json"]
    assert (tmp_path / "front.json").read_text() == '{\n "window": 2\n}\n'


def test_two_writers_of_one_file_at_once_each_write_their_own_and_one_wins_whole(tmp_path):
    """`roombots plot` while the run draws its own curve: with one temporary for both, the
    second writer's rename found it gone (FileNotFoundError)."""
    import threading

    from bus.runtime import written_then_renamed

    path = tmp_path / "learning.png"
    first_written, second_done = threading.Event(), threading.Event()
    errors = []

    def first():
        try:
            with written_then_renamed(path) as partial:
                partial.write_text("first")
                first_written.set()
                second_done.wait(10)
        except OSError as err:
            errors.append(err)

    writer = threading.Thread(target=first)
    writer.start()
    first_written.wait(10)
    with written_then_renamed(path) as partial:
        partial.write_text("second")
    second_done.set()
    writer.join()
    assert errors == [] and path.read_text() == "first"
    assert [p.name for p in tmp_path.iterdir()] == ["learning.png"]


def test_a_json_file_written_by_another_writer_meanwhile_is_replaced_whole_without_an_error(tmp_path, monkeypatch):
    """Two processes of one module write one checkpoint: with one temporary for both, the
    second's write went out under the first's rename, whose own rename then failed, and its
    module deleted the checkpoint and stopped writing any."""
    import os
    import threading

    from bus import runtime

    path = tmp_path / "front.json"
    replace, others = os.replace, []

    def another_writer_first(source, target):
        if not others:  # the first writer, about to rename: the other writes the file whole meanwhile
            others.append(threading.Thread(target=write_json_atomic, args=(path, {"writer": "other"})))
            others[0].start()
            others[0].join()
        replace(source, target)

    monkeypatch.setattr(runtime.os, "replace", another_writer_first)
    write_json_atomic(path, {"writer": "first"})
    assert json.loads(path.read_text()) == {"writer": "first"}
    assert [p.name for p in tmp_path.iterdir()] == ["front.json"]


def test_a_file_of_a_name_near_the_longest_is_still_written_through_a_temporary(tmp_path):
    """The writer's tag in the temporary's name made a 250-byte clip name fail (File name too long)."""
    from bus.runtime import NAME_MAX_BYTES, written_then_renamed

    path = tmp_path / ("a" * (NAME_MAX_BYTES - 5) + ".mp4")
    with written_then_renamed(path) as partial:
        assert len(partial.name) <= NAME_MAX_BYTES and partial.name.endswith(".partial.mp4")
        partial.write_text("clip")
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_every_process_loop_raises_a_stop_that_a_call_into_zenoh_swallowed(monkeypatch):
    """The signal handler records the stop; the inbox, where every process loop waits, raises it."""
    from bus import runtime

    monkeypatch.setattr(runtime, "_stop_signal", [])
    assert runtime.Inbox().get(0.0) is None
    monkeypatch.setattr(runtime, "_stop_signal", ["SIGTERM"])
    with pytest.raises(runtime.Stop, match="SIGTERM"):
        runtime.Inbox().get(0.0)


def test_a_stop_raised_while_a_line_is_logged_leaves_the_logging_call(capsys):
    """SIGTERM during a log line's write (a module retrying its connection logs every attempt)
    must stop the process, not be printed as a logging error and lost."""
    import io
    import logging

    from bus import runtime

    class InterruptedStream(io.StringIO):
        def write(self, text):
            raise runtime.Stop("SIGTERM")

    log = logging.getLogger("test_runtime.stop_in_logging")
    handler = logging.StreamHandler(InterruptedStream())
    log.addHandler(handler)
    log.propagate = False
    try:
        with pytest.raises(runtime.Stop, match="SIGTERM"):
            log.warning("cannot open the Zenoh session yet; retrying")
    finally:
        log.removeHandler(handler)
    assert "Logging error" not in capsys.readouterr().err


def test_a_stopped_process_still_gets_what_its_inbox_had_queued(monkeypatch):
    """A launcher stopped mid-run records the reports that had arrived but were not handled."""
    from bus import runtime

    inbox = runtime.Inbox()
    for n in range(3):
        inbox._queue.put(("roombots/robot/module/spine/status", bytes([n])))
    monkeypatch.setattr(runtime, "_stop_signal", ["SIGTERM"])
    assert [payload for _, payload in inbox.pending()] == [b"\x00", b"\x01", b"\x02"]
    assert inbox.pending() == []


def test_the_first_sigterm_raises_stop_and_is_recorded_and_later_ones_do_nothing(monkeypatch):
    import os
    import signal
    import time

    from bus import runtime

    monkeypatch.setattr(runtime, "_stop_signal", [])
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        runtime.raise_stop_on_signals()
        with pytest.raises(runtime.Stop, match="SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)  # the handler raises before this ends
        os.kill(os.getpid(), signal.SIGINT)  # while the stop cleans up
        time.sleep(0.1)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    assert runtime._stop_signal == ["SIGTERM"]


PROCESS_WHOSE_BODY_RAISES = """
import argparse, sys
from bus.runtime import Unusable, add_process_arguments, run_process
from bus.validate import Diverged

def body(session):
    raise {error}

parser = argparse.ArgumentParser()
add_process_arguments(parser, "nothing")
sys.exit(run_process(parser.parse_args(), body))
"""


PROCESS_SIGNALLED_AS_ITS_SESSION_CLOSES = """
import argparse, os, signal, sys, time
import bus.session
from bus.runtime import add_process_arguments, configure_logging, run_process

class ClosedUnderASignal:
    def __init__(self, session):
        self._session = session

    def __getattr__(self, name):
        return getattr(self._session, name)

    def close(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.5)
        self._session.close()

open_session = bus.session.open_session
bus.session.open_session = lambda *args, **kwargs: ClosedUnderASignal(open_session(*args, **kwargs))
parser = argparse.ArgumentParser()
add_process_arguments(parser, "nothing")
configure_logging("test", "", False)
sys.exit(run_process(parser.parse_args(), lambda session: None))
"""


def process_running(source: str, *args: str):
    """A process shell (Python ``source``) run in a process of its own; its CompletedProcess."""
    import subprocess
    import sys

    from bus.session import free_tcp_port, loopback_endpoint

    return subprocess.run([sys.executable, "-c", source, "--robot", "r", "--no-scouting", "--listen",
                           loopback_endpoint(free_tcp_port()), *args], capture_output=True, text=True, timeout=60)


def process_whose_body_raises(error: str, *args: str):
    """A process shell whose body raises ``error`` (Python source) once its session is open."""
    return process_running(PROCESS_WHOSE_BODY_RAISES.format(error=error), *args)


def test_a_process_signalled_as_its_session_closes_ends_in_one_line_with_exit_code_130():
    """A module that had ended on the launcher's stop was still closing its session when the
    clean-up's SIGTERM came: a traceback, and exit code 1."""
    done = process_running(PROCESS_SIGNALLED_AS_ITS_SESSION_CLOSES)
    assert done.returncode == 130 and "Traceback" not in done.stderr, done.stderr
    assert "stopping on SIGTERM" in done.stderr


def test_an_input_found_unusable_after_the_session_opened_ends_the_process_with_exit_code_2():
    done = process_whose_body_raises(
        'Unusable("--resume: m.json cannot be resumed in this run: it holds a frozen learner")')
    assert done.returncode == 2, done.stderr
    assert "cannot be resumed in this run: it holds a frozen learner" in done.stderr and "Traceback" not in done.stderr


def test_a_simulation_that_diverged_ends_the_process_in_one_line_with_exit_code_2():
    """The world's physics or a module's oscillators: their settings, so a restart would end alike."""
    done = process_whose_body_raises('Diverged("the physics diverged (NaN/Inf speed) at t = 3.00 s")')
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].endswith("the physics diverged (NaN/Inf speed) at t = 3.00 s")
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("options, cause", [
    (["--zenoh-config", "CONFIG"], "; is --zenoh-config this process's own file? A router's access rules drop, "
                                   "without a word, what its user may not ask"),
    ([], "; is the run's robot named 'r' (--robot here, the launcher's --name)?"),  # a world: it listens only
    (["--connect", "PEER"], "; is the run's robot named 'r' (--robot here, the launcher's --name), and is its world "
                            "up and reachable where --connect says?"),
])
def test_a_query_nobody_answers_suspects_the_credentials_where_there_are_some_else_the_robot_name(tmp_path, options,
                                                                                                  cause):
    """A module given another module's --zenoh-config is refused by the router without a word."""
    import zenoh

    from bus.session import free_tcp_port, loopback_endpoint, zenoh_config

    config = tmp_path / "module-front.json5"
    config.write_text("{}")
    peer_endpoint = loopback_endpoint(free_tcp_port())
    with zenoh.open(zenoh_config(listen=[peer_endpoint])):
        done = process_whose_body_raises('TimeoutError("no answer on roombots/r/world/neighbours within 5 s")',
                                         *[{"CONFIG": str(config), "PEER": peer_endpoint}.get(a, a) for a in options])
    assert done.returncode == 1, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.endswith("no answer on roombots/r/world/neighbours within 5 s" + cause), last


@pytest.mark.parametrize("started_by_launcher", [True, False])
def test_only_a_process_the_launcher_started_ends_with_its_parent(tmp_path, started_by_launcher):
    """A module started by hand on another host (nohup, a start script) must outlive the shell
    that started it; one the launcher started must not outlive a launcher killed with SIGKILL."""
    import os
    import signal
    import subprocess
    import sys
    import time

    child = ("from bus.runtime import exit_with_parent; exit_with_parent(); "
             "import time; print('up', flush=True); time.sleep(30)")
    marker = "ROOMBOTS_LAUNCHER_PID=$$ " if started_by_launcher else ""
    pid_file, up_file = tmp_path / "pid", tmp_path / "up"
    env = {k: v for k, v in os.environ.items() if k != "ROOMBOTS_LAUNCHER_PID"}
    # The shell starts the child, waits until it is up (past its prctl), then exits.
    shell = (f"{marker}{sys.executable} -c \"{child}\" > {up_file} & echo $! > {pid_file}; "
             f"while ! [ -s {up_file} ]; do sleep 0.05; done")
    subprocess.run(["sh", "-c", shell], env=env, timeout=30, check=True)
    pid = int(pid_file.read_text())
    try:
        if started_by_launcher:
            deadline = time.monotonic() + 10
            while running(pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not running(pid), "a process the launcher started outlived it"
        else:
            time.sleep(2)
            assert running(pid), "a process started by hand ended with the shell that started it"
    finally:
        if running(pid):
            os.kill(pid, signal.SIGKILL)


def test_the_launchers_stop_is_logged_with_or_without_a_reason(caplog):
    """A process started by hand that the launcher stopped ended without a word."""
    import logging

    from bus.runtime import is_stop
    from bus.schema import STOP, Control

    with caplog.at_level(logging.INFO, logger="bus.runtime"):
        assert is_stop(Control(STOP).encode()) and is_stop(Control(STOP, "the world exited").encode())
    assert [(r.levelname, r.getMessage()) for r in caplog.records] == [
        ("INFO", "the launcher's stop: its run ended, or its user stopped it"),
        ("ERROR", "the launcher gave the run up: the world exited")]


def test_a_query_that_goes_unanswered_says_it_is_still_asking_once(monkeypatch, caplog):
    """A module given a wrong endpoint logged its session as open, then nothing for the whole
    start-up timeout."""
    import logging

    import bus.runtime as runtime
    from bus.schema import Settings

    monkeypatch.setattr(runtime, "QUERY_SILENCE_SAID_S", 0.0)
    session = SimpleNamespace(get=lambda key, timeout: [])
    with caplog.at_level(logging.INFO, logger="bus.runtime"), pytest.raises(TimeoutError):
        runtime.query(session, "roombots/robot/world/settings", Settings, timeout_s=0.35)
    assert [r.getMessage() for r in caplog.records] == [
        "no answer on roombots/robot/world/settings yet; asking again until 0.35 s have passed"]
