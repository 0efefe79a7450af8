"""`roombots bench` keeps every run it makes inside its --out, whatever --robots names."""

from __future__ import annotations

from pathlib import Path

import pytest

from launch.bench import run_dir_name


@pytest.mark.parametrize("robot, name", [("type1", "type1"), ("chain:5", "chain_5"), ("legged:2", "legged_2"),
                                         ("/home/someone/robots/bot.json", "bot"), ("../bot.json", "bot")])
def test_a_robots_run_directories_are_inside_the_bench_out_dir(robot, name):
    assert run_dir_name(robot) == name
    out = Path("runs/bench")
    assert (out / f"{run_dir_name(robot)}-zenoh-traced").parent == out
