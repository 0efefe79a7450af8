"""The `roombots` command (also `python -m launch`): launch.cli's main, with Ctrl-C and
SIGTERM handled where launch.cli cannot handle them, before its imports (MuJoCo, Numba: a
second or more) have finished and after its command has returned."""

from __future__ import annotations

import os
import signal
import sys

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""bus.runtime.STOP_SIGNALS; not imported from there, as that imports Zenoh and msgpack before
the handlers below are in place."""


def _stopped_while_loading(_signum, _frame) -> None:
    # Nothing has started yet; a KeyboardInterrupt would print a traceback from deep in an import.
    print("interrupted", file=sys.stderr)
    os._exit(130)


def main() -> int:
    for sig in STOP_SIGNALS:
        signal.signal(sig, _stopped_while_loading)
    from launch.cli import main as command_line

    signal.signal(signal.SIGINT, signal.default_int_handler)  # launch.cli sets SIGTERM's own
    code = command_line(own_process=True)
    # Done: a signal now must not kill the process and turn its exit code into the signal's
    # (the interpreter resets Python-level handlers as it exits; it leaves SIG_IGN alone).
    from bus.runtime import ignore_stop_signals_until_exit  # imported by launch.cli already

    ignore_stop_signals_until_exit()
    return code
