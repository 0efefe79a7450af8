"""`roombots` run in the test's own process, for option and file errors that need no run."""

from __future__ import annotations


def roombots_here(capsys, *args: str) -> tuple[int, str]:
    """`roombots ARGS` run by this process's ``launch.cli.main`` (the entry point of the
    console script, without an interpreter's start-up per case): exit code and stderr."""
    from launch.cli import main

    try:
        code = main(list(args))
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err
