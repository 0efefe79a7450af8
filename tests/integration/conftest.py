"""Integration tests start the real processes over real Zenoh on loopback, and always
clean up after themselves: every process a test's launcher started is killed at teardown."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.shared import running


PATIENT = ("--step-deadline", "60")
"""For zenoh runs that must equal another run bit for bit, or count their faults: a module
that a loaded machine keeps off the CPU for the default 2 s would be locked as unresponsive."""

_prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl  # looked up here: the child may not load a library
PR_SET_PDEATHSIG = 1


def dies_with_pytest() -> None:
    """``preexec_fn`` of every process a test starts: SIGTERM for it when pytest dies (a CI
    timeout's SIGKILL runs no fixture's teardown), so that a launcher still running stops
    its children too."""
    _prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def catches_sigterm(pid: int) -> bool:
    """Whether process ``pid`` has a handler of its own for SIGTERM (its signal mask in /proc)."""
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    caught = next(line for line in status if line.startswith("SigCgt:"))
    return bool(int(caught.split()[1], 16) >> (signal.SIGTERM - 1) & 1)


def wait_until_it_catches_sigterm(pid: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not catches_sigterm(pid):
        assert time.monotonic() < deadline, f"process {pid} installed no SIGTERM handler within {timeout_s} s"
        time.sleep(0.005)


def launched_by(launcher_pid: int) -> list[int]:
    """PIDs of live processes that a launcher started (they carry its pid in their environment)."""
    marker = f"ROOMBOTS_LAUNCHER_PID={launcher_pid}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if marker in (entry / "environ").read_bytes().split(b"\0") and running(int(entry.name)):
                found.append(int(entry.name))
        except OSError:
            continue
    return found


def sigterm_a_thread_other_than_the_main_one(pid: int) -> None:
    """Send SIGTERM to one of process pid's other threads: the kernel may hand a signal sent to
    the process (the launcher's stop, a parent-death signal, Ctrl-C) to any of its threads."""
    other = next(int(tid) for tid in os.listdir(f"/proc/{pid}/task") if int(tid) != pid)
    assert ctypes.CDLL("libc.so.6").tgkill(pid, other, signal.SIGTERM) == 0


def wait_until_gone(launcher_pid: int, timeout_s: float = 60.0) -> list[int]:
    """The processes of launcher_pid's still running once they are gone or timeout_s has passed
    (long: on a loaded machine, seven of them must each notice, close Zenoh and exit)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = launched_by(launcher_pid)
        if not left:
            return []
        time.sleep(0.1)
    return launched_by(launcher_pid)


def repeat_while_running(launcher: subprocess.Popen, action, period_s: float, timeout_s: float = 300) -> str:
    """Call ``action()`` every period_s in a thread until the launcher exits; its stderr."""
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            action()
            stop.wait(period_s)

    worker = threading.Thread(target=loop)
    worker.start()
    try:
        _, err = launcher.communicate(timeout=timeout_s)
    finally:
        stop.set()
        worker.join()
    return err


class Roombots:
    """Starts `roombots` commands and kills whatever they leave behind."""

    def __init__(self) -> None:
        self.launchers: list[subprocess.Popen] = []

    def start(self, *args: str, **kwargs) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-m", "launch", *args], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, preexec_fn=dies_with_pytest, **kwargs)
        self.launchers.append(proc)
        return proc

    def run(self, *args: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
        proc = self.start(*args)
        out, err = proc.communicate(timeout=timeout_s)
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)

    def cleanup(self) -> None:
        for proc in self.launchers:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            for pid in launched_by(proc.pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


REFERENCE_RUN = ("--robot", "type1", "--duration", "10", "--seed", "5")
"""The run that the runs of processes started by hand, or on other hosts, must equal."""


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory) -> Path:
    """REFERENCE_RUN in process."""
    out = tmp_path_factory.mktemp("reference") / "run"
    done = subprocess.run([sys.executable, "-m", "launch", "run", *REFERENCE_RUN, "--engine", "inproc",
                           "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(autouse=True)
def nothing_this_process_launched_outlives_the_test():
    """Kills what a zenoh run inside pytest itself (roombots_here, execute_run) left behind
    when its test failed: such processes are pytest's own children, which no Roombots tracks."""
    yield
    for pid in launched_by(os.getpid()):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.fixture
def by_hand():
    """Processes a test starts itself, killed at teardown."""
    procs: list[subprocess.Popen] = []

    def start(argv: list[str], log: Path) -> subprocess.Popen:
        with open(log, "w") as stream:
            procs.append(subprocess.Popen([sys.executable, "-m", *argv], stdout=stream, stderr=subprocess.STDOUT,
                                          preexec_fn=dies_with_pytest))
        return procs[-1]

    try:
        yield start
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()


@pytest.fixture
def roombots():
    runner = Roombots()
    try:
        yield runner
    finally:
        runner.cleanup()
