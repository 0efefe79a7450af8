"""`roombots` without a command lists the commands, and every command's --help works."""

from __future__ import annotations

import pytest

from launch.cli import main

COMMANDS = ("run", "router", "trace", "bench", "experiment", "render", "plot")


def test_no_command_lists_every_command_and_fails(capsys):
    assert main([]) == 2
    error = capsys.readouterr().err
    assert all(f"    {command} " in error for command in COMMANDS), error


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_explains_itself(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: roombots {command}")
