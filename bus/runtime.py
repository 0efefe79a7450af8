"""What every process shell needs around its Zenoh session: logging, an inbox, queries,
signals and leaving when the launcher dies."""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import queue
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import zenoh

from bus import keys
from bus.queues import take_waiting
from bus.schema import STOP, Control, Message, MessageError, Refusal
from bus.validate import RunCannotGoOn, positive_number

logger = logging.getLogger(__name__)
HALT_WAIT_S = 30.0
"""How long a module that sent a Halt (the run cannot go on), and the world that heard one,
wait for the launcher's stop before they leave (s)."""
M = TypeVar("M", bound=Message)
DROP_LOG_INTERVAL_S = 5.0
RECEIPT_TIMEOUT_S = 30.0
"""How long a process waits, before leaving, for the launcher to read what it sent (s)."""
ALIVE, GONE = b"+", b"-"
"""Inbox payloads of liveliness samples."""


module_id = keys.id_argument("module id")
"""argparse type of a module id option."""
robot_name = keys.id_argument("robot name")
"""argparse type of a robot name option."""


def add_process_arguments(parser: argparse.ArgumentParser, waits_for: str) -> None:
    """Options every process shell has: --robot, --startup-timeout, -v and the Zenoh flags."""
    from bus.session import add_zenoh_arguments

    parser.add_argument("--robot", default="robot", type=robot_name,
                        help="robot name, the key prefix shared by all its processes (default: robot)")
    parser.add_argument("--startup-timeout", type=positive_number, default=60.0, metavar="SECONDS",
                        help=f"how long to wait for the Zenoh endpoints to connect to, and for {waits_for} (default: 60)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_zenoh_arguments(parser)


OWN_PACKAGES = ("bus", "launch", "module_agent", "reward_broadcaster", "world_sim")
"""The loggers that ``-v`` turns to debug level; other libraries' (Matplotlib's font search,
Numba's compiler) stay at the process's level, or their debug lines would bury ours."""


def log_debug_of_own_packages(verbose: bool) -> None:
    """``-v``: our packages' loggers at debug level."""
    for package in OWN_PACKAGES:
        logging.getLogger(package).setLevel(logging.DEBUG if verbose else logging.NOTSET)


def configure_logging(role: str, ident: str = "", verbose: bool = False) -> None:
    """Log lines carry the process's role and id, e.g. ``module[leg_fl]``; verbose: our
    packages' debug lines too."""
    name = f"{role}[{ident}]" if ident else role
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s %(levelname)s {name} %(name)s: %(message)s",
                        stream=sys.stderr)
    log_debug_of_own_packages(verbose)


def exit_with_parent() -> None:
    """A process the launcher started (ROOMBOTS_LAUNCHER_PID in its environment) asks Linux
    for SIGTERM when its parent dies, so that none outlives a launcher killed with SIGKILL.
    One started by hand (on another host, by a start script, under nohup) outlives the shell
    that started it."""
    parent = os.environ.get("ROOMBOTS_LAUNCHER_PID")
    if parent:
        exit_with(int(parent))


def exit_with(parent_pid: int, death_signal: int = signal.SIGTERM) -> None:
    """Ask Linux for ``death_signal`` when this process's parent dies; exit at once if
    ``parent_pid``, which started it, is gone already (its orphan is then another's child)."""
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(pr_set_pdeathsig, death_signal)
    if os.getppid() != parent_pid:
        sys.exit("launcher is gone")


def is_stop(payload: bytes) -> bool:
    """Whether a ``control`` payload is the launcher's stop (MessageError if it is no
    Control). A stop is logged, one that gives the run up with the launcher's reason: a process
    started by hand would otherwise just end."""
    control = Control.decode(payload)
    if control.command == STOP and control.reason:
        logger.error("the launcher gave the run up: %s", control.reason)
    elif control.command == STOP:
        logger.info("the launcher's stop: its run ended, or its user stopped it")
    return control.command == STOP


class Stop(BaseException):
    """Raised in the main thread by SIGTERM/SIGINT so that shells leave through finally. Like
    KeyboardInterrupt it is no Exception, so no ``except Exception`` swallows it: logging's
    handlers, for one, would print a stop that came while a line was written as their own
    error and go on."""


_stop_signal: list[str] = []
"""The name of the first SIGTERM/SIGINT received, once one was."""


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Ctrl-C and the SIGTERM of a launcher, a sweep or a system shutting down."""


_ignored_until_exit: list[bool] = []
"""Holds True once ignore_stop_signals_until_exit was called."""


def ignore_stop_signals_until_exit() -> None:
    """Ignore STOP_SIGNALS from now until the process exits, also after the stop_signals_handled
    blocks it is in, which restore no handler then: for a command whose work is done, whose
    exit code a signal must no longer turn into a stop's (not for a command run in a process
    that goes on after it, a test's)."""
    _ignored_until_exit.append(True)
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)


@contextlib.contextmanager
def stop_signals_handled(handler):
    """Within, STOP_SIGNALS go to ``handler`` (a function of the signal and frame, or
    signal.SIG_IGN); the handlers before are restored after, unless the block called
    ignore_stop_signals_until_exit. Outside the main thread, which cannot set handlers,
    nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        if not _ignored_until_exit:
            for sig, before in previous.items():
                signal.signal(sig, before)


def _raise_stop(signum, _frame) -> None:
    if not _stop_signal:
        _stop_signal.append(signal.Signals(signum).name)
        raise Stop(_stop_signal[0])


def raise_stop_on_signals() -> None:
    """The first SIGTERM/SIGINT raises Stop; later ones do nothing, so that they cannot cut the
    stop's clean-up short (a launcher killed outright sends its children its parent-death
    signal once for each of its threads that exits)."""
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)


def stop_raised_on_signals():
    """A context within which the first SIGTERM/SIGINT raises Stop, as raise_stop_on_signals
    has it; the handlers before are restored after."""
    return stop_signals_handled(_raise_stop)


def raise_if_stopped() -> None:
    """Raise Stop if a signal asked for one, also when its Stop was raised where it got lost
    (inside a call into Zenoh, which swallows it)."""
    if _stop_signal:
        raise Stop(_stop_signal[0])


class Inbox:
    """Samples from any number of subscriptions, handed to the main thread in arrival order."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._subscribers: list = []
        self.dropped = 0
        self._last_drop_log = 0.0

    def subscribe(self, session: zenoh.Session, key: str) -> None:
        put = self._queue.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), sample.payload.to_bytes()))

        self._subscribers.append(session.declare_subscriber(key, on_sample))

    def subscribe_liveliness(self, session: zenoh.Session, key: str) -> None:
        """Liveliness tokens appearing (payload ALIVE) and disappearing (payload GONE),
        including those already up when subscribing."""
        put = self._queue.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), GONE if sample.kind == zenoh.SampleKind.DELETE else ALIVE))

        self._subscribers.append(session.liveliness().declare_subscriber(key, on_sample, history=True))

    def serve(self, session: zenoh.Session, key: str) -> None:
        """A queryable whose queries' payloads join the inbox like samples; each query is
        answered (with its own payload) once its payload is queued, so the asker knows the
        main thread will see it before anything the asker sends afterwards."""
        put = self._queue.put

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            put((key, payload))
            query.reply(key, payload)

        self._subscribers.append(session.declare_queryable(key, on_query))

    def get(self, timeout_s: float) -> tuple[str, bytes] | None:
        """The next sample, or None after timeout_s. Every process loop waits here, so this is
        where a stop whose Stop a call into Zenoh swallowed is raised again."""
        raise_if_stopped()
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def pending(self) -> list[tuple[str, bytes]]:
        """Every sample queued so far, taken without waiting (and without raising on a stop:
        this is for what arrived before a stopped process closes its files)."""
        return take_waiting(self._queue)

    def drop(self, key: str, error: Exception) -> None:
        """Count a message that failed to decode or validate; log at most every few seconds."""
        self.dropped += 1
        now = time.monotonic()
        if now - self._last_drop_log >= DROP_LOG_INTERVAL_S:
            self._last_drop_log = now
            logger.warning("dropped message on %s (%d dropped so far): %s", key, self.dropped, error)


class QueryRefused(Exception):
    """A queryable answered a query with a Refusal (its reason is in the message)."""


class Unusable(Exception):
    """An input the process found it cannot use only once its session was open (a checkpoint
    of another run's settings, say): it ends with exit code 2, like a bad option."""


EXIT_UNUSABLE = 2
"""A process shell's exit code for an input it cannot use (Unusable, a bad --zenoh-config):
a restart given the same input would end alike."""

EXIT_SIGNALLED = 130
"""A process shell's exit code once SIGTERM or SIGINT stopped it (as the launcher's own), so
that a launcher tells a module or broadcaster someone stopped from one whose run ended."""


def stopped_exit_code() -> int:
    """The exit code of a shell that left on a Stop: EXIT_SIGNALLED once a signal came, else
    0 (a stop command)."""
    return EXIT_SIGNALLED if _stop_signal else 0


@contextlib.contextmanager
def reading(what: str):
    """Read the fields of a reply inside this block: a field it lacks or holds out of shape (a
    world of another version, say) ends the process as Unusable, naming ``what``."""
    try:
        yield
    except (KeyError, TypeError, ValueError, AttributeError, ArithmeticError) as err:
        problem = f"no {err}" if isinstance(err, KeyError) else str(err)
        raise Unusable(f"{what} cannot be used by this version: {problem}") from None


QUERY_SILENCE_SAID_S = 5.0
"""After how long without an answer ``query`` logs that it is still asking (s)."""


def query(session: zenoh.Session, key: str, message_type: type[M], timeout_s: float, stop: Callable[[], bool] = lambda: False) -> M:
    """Ask a queryable until it answers with a valid ``message_type`` or timeout_s passes; a
    Refusal raises QueryRefused with its reason. At the deadline: Unusable if every answer was
    malformed (a world of another schema version, say), else TimeoutError."""
    start = time.monotonic()
    deadline, silent_said = start + timeout_s, False
    malformed: MessageError | None = None
    while time.monotonic() < deadline and not stop():
        if not silent_said and time.monotonic() - start >= QUERY_SILENCE_SAID_S:
            silent_said = True  # a wrong endpoint or robot name would be silent until the deadline
            logger.info("no answer on %s yet; asking again until %g s have passed", key, timeout_s)
        for reply in session.get(key, timeout=1.0):
            if reply.ok is None:
                try:
                    refusal = Refusal.decode(reply.err.payload.to_bytes())
                except MessageError:
                    continue  # Zenoh's own error (a timeout): ask again
                raise QueryRefused(f"{key}: {refusal.reason}")
            try:
                return message_type.decode(reply.ok.payload.to_bytes())
            except MessageError as err:
                if malformed is None:  # once: it is asked again ten times a second
                    logger.warning("bad reply on %s: %s; asking again until %s s have passed", key, err, timeout_s)
                malformed = err
        time.sleep(0.1)
    if malformed is not None:
        raise Unusable(f"the only answers on {key} within {timeout_s} s were malformed: {malformed}")
    raise TimeoutError(f"no answer on {key} within {timeout_s} s")


def serve_receipts(session: zenoh.Session, robot: str) -> zenoh.Queryable:
    """The launcher's side of ``wait_until_read``: answer every question on the receipt key,
    for as long as the session is open."""
    key = keys.receipt_key(robot)
    return session.declare_queryable(key, lambda question: question.reply(key, b""))


def wait_until_read(session: zenoh.Session, robot: str, timeout_s: float = RECEIPT_TIMEOUT_S) -> bool:
    """Wait until the launcher has read everything this process sent (see ``keys.receipt_key``),
    at most timeout_s; False if no launcher answered (none is up: it returns at once)."""
    return any(reply.ok is not None for reply in session.get(keys.receipt_key(robot), timeout=timeout_s))


def wait_for_launcher(session: zenoh.Session, robot: str, timeout_s: float) -> bool:
    """Ask the launcher's receipt queryable until it answers, at most timeout_s; False if none did.

    In peer mode a new session links with each peer as gossip finds it, so what it publishes
    first may reach some subscribers and not others. When two peers link, each sends the other
    its subscribers before its queryables (Zenoh's routing: pubsub_new_face, then
    queries_new_face), so once the launcher's queryable has answered, this session knows the
    launcher's subscribers and what it publishes reaches them."""
    deadline = time.monotonic() + timeout_s
    while True:
        if wait_until_read(session, robot, min(1.0, max(0.05, deadline - time.monotonic()))):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def add_launcher_wait_argument(parser: argparse.ArgumentParser, first: str) -> None:
    """--wait-for-launcher, for a process whose ``first`` messages the launcher must record."""
    parser.add_argument("--wait-for-launcher", action="store_true",
                        help=f"send the first {first} only once the launcher (roombots run, which passes this) "
                             "answers, at most --startup-timeout, so that it records them all")


def await_launcher(args: argparse.Namespace, session: zenoh.Session) -> None:
    """Honour --wait-for-launcher (see wait_for_launcher); without an answer, go on and warn."""
    if args.wait_for_launcher and not wait_for_launcher(session, args.robot, args.startup_timeout):
        logger.warning("no launcher answered within %s s: it may miss the first messages", args.startup_timeout)


def run_process(args, body: Callable[[zenoh.Session], None]) -> int:
    """The common life of a process shell: leave with the launcher, turn SIGTERM/SIGINT into
    Stop, open the session, run ``body``, wait until the launcher has read what it sent, and
    always close the session. Exit code 0 on a normal end or a stop command, EXIT_SIGNALLED
    (130) on a stop by SIGTERM/SIGINT, 1 when something it
    waited for never came (or refused it) or the session cannot open (an endpoint that does
    not answer, or a --zenoh-config whose content Zenoh refuses only then), 2 for a
    --zenoh-config that is no Zenoh configuration or another input the body found Unusable,
    or a run that cannot go on (RunCannotGoOn: physics or oscillators that diverged, a learner
    that failed)."""
    from bus.session import CONNECT_FAILURE, open_session, zenoh_error_text

    exit_with_parent()
    raise_stop_on_signals()
    try:
        session = open_session(args, retry_s=args.startup_timeout, check_stop=raise_if_stopped)
    except Stop as sig:  # stopped while the session was still opening (an endpoint not up yet)
        logger.info("stopping on %s", sig)
        return stopped_exit_code()
    except zenoh.ZError as err:
        # A router refuses a user of wrong credentials as if it were down.
        if not str(err).startswith(CONNECT_FAILURE):  # a port to listen on that is taken, say
            credentials = ""
        elif args.zenoh_config:
            credentials = "; if a router listens there, is --zenoh-config this process's own file, of this run " \
                          "(each secure run makes new passwords)?"
        else:
            credentials = "; if a --secure run's router listens there, give this process its --zenoh-config " \
                          "(DIR/secure/<its name>.json5)"
        logger.error("cannot open the Zenoh session: %s%s", zenoh_error_text(err), credentials)
        return 1
    except ValueError as err:  # a --zenoh-config that is no Zenoh configuration
        logger.error("%s", err)
        return EXIT_UNUSABLE
    try:
        body(session)
        if not wait_until_read(session, args.robot):
            logger.info("no launcher confirmed it read this process's last messages")
    except Stop as sig:
        logger.info("stopping on %s", sig)
        return stopped_exit_code()
    except (TimeoutError, QueryRefused) as err:
        # Nothing answers a key of another robot name, and a router's access rules drop what a
        # user may not ask, silently: name the likely cause.
        if not isinstance(err, TimeoutError):
            cause = ""
        elif args.zenoh_config:
            cause = "; is --zenoh-config this process's own file? A router's access rules drop, without a word, " \
                    "what its user may not ask"
        else:
            cause = f"; is the run's robot named {args.robot!r} (--robot here, the launcher's --name)" + (
                ", and is its world up and reachable where --connect says?" if args.connect else "?")
        logger.error("%s%s", err, cause)
        return 1
    except (Unusable, RunCannotGoOn) as err:  # the settings or a learner, not this process: a restart ends alike
        logger.error("%s", err)
        return EXIT_UNUSABLE
    finally:
        try:
            session.close()
        except Stop as sig:  # its work had ended (the launcher's stop, say) when the signal came
            logger.info("stopping on %s", sig)
    return stopped_exit_code()


def make_directory(path: Path, option: str) -> None:
    """Make the directory that ``option`` (e.g. --out) names; ValueError naming the option if
    it cannot be one."""
    if path.exists() and not path.is_dir():  # a device or socket is no file either
        raise ValueError(f"{option} {path} is {'a file, not' if path.is_file() else 'not'} a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"{option} {path}: cannot make the directory: {err.strerror or err}") from None


def check_writable(path: Path, option: str) -> None:
    """ValueError naming ``option`` if no file can be made in directory ``path`` (a read-only
    mount, another user's), found with a trial file: os.access grants root a directory that
    still refuses files (/sys/fs)."""
    try:
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as err:
        raise ValueError(f"{option} {path}: cannot write in the directory: {err.strerror or err}") from None


NAME_MAX_BYTES = 255
"""The longest file name Linux's file systems take (NAME_MAX)."""


@contextlib.contextmanager
def written_then_renamed(path: Path, temporary: Path | None = None):
    """A file beside ``path`` to write within the block (default ``.NAME.PID-THREAD.partial.SUFFIX``,
    NAME cut short where the whole would pass NAME_MAX_BYTES: its own to each writer, as two may
    draw one run's curve at once; the suffix still tells a writer the format), renamed over
    ``path`` once the block ends and removed if it fails: ``path`` is never torn, and an
    earlier one stays as it was."""
    if temporary is None:
        tail, stem = f".{os.getpid():x}-{threading.get_native_id():x}.partial{path.suffix}", path.stem
        while len(os.fsencode(f".{stem}{tail}")) > NAME_MAX_BYTES and len(stem) > 1:  # room for the tail
            stem = stem[:-1]
        temporary = path.with_name(f".{stem}{tail}")
    try:
        yield temporary
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):  # the write's error is the one to report
            temporary.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: object) -> None:
    """Write JSON to a temporary file of this writer's own and rename it over path: never a
    half-written file, and of two writers at once (two processes of one module checkpointing)
    the last whole."""
    with written_then_renamed(path) as tmp:
        # No fsync: measured, it slowed a lockstep run by 3–7 % (every module writes its
        # checkpoint at each iteration's start, on the tick's path); a crashed process leaves
        # the old file or the new one without it, and ext4 flushes a file renamed over another.
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
