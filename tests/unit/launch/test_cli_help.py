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


def test_a_trace_without_its_arguments_names_them_as_its_usage_line_does(capsys):
    """argparse named the first by its dest, "action", which the usage line does not show."""
    with pytest.raises(SystemExit):
        main(["trace"])
    usage, error = capsys.readouterr().err.strip().splitlines()
    assert usage == "usage: roombots trace [-h] [-v] {summary,check} file"
    assert error == "roombots trace: error: the following arguments are required: {summary,check}, file"


COMMAND_LINES = {"run": [], "router": [], "trace": ["check", "run.mcap"], "bench": [], "experiment": ["all"],
                 "render": ["runs/demo", "--out", "gait.mp4"], "plot": ["runs/demo"]}
"""The least each command parses."""


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("where", ["before", "after"])
def test_verbose_goes_before_or_after_the_command(command, where):
    from launch.cli import build_parser

    line = [command, *COMMAND_LINES[command]]
    parser = build_parser()
    assert parser.parse_args(["-v", *line] if where == "before" else [*line, "-v"]).verbose
    assert not parser.parse_args(line).verbose
