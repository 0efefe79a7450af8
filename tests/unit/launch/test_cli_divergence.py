"""`roombots run` on a simulation that blows up: one line of error, exit code 1, and the
files of what ran before, not a traceback."""

from __future__ import annotations

import json

import numpy as np

from launch.cli import main
from reward_broadcaster.core import RewardConfig
from world_sim.world import World, WorldConfig

BLOW_UP_AT_S = 1.6 * RewardConfig.window_s
"""One whole reward window is recorded before it."""
BLOW_UP_AT_TICK = round(BLOW_UP_AT_S / WorldConfig.control_period_s)


def test_a_diverged_inproc_run_ends_with_an_error_and_keeps_its_files(tmp_path, monkeypatch, capsys):
    healthy_step = World.step

    def step(world: World) -> None:
        if world.tick == BLOW_UP_AT_TICK:
            world.data.qvel[7] = np.nan
        healthy_step(world)

    monkeypatch.setattr(World, "step", step)
    out = tmp_path / "run"
    code = main(["run", "--engine", "inproc", "--no-progress", "--duration", str(4 * RewardConfig.window_s),
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert f"error: the physics diverged (NaN/Inf speed) at t = {BLOW_UP_AT_S:.2f} s" in err and str(out) in err
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["windows"] == 1
    assert (out / "rewards.csv").read_text().count("\n") == 2  # header and the window before the blow-up
    assert (out / "learning.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # drawn for what ran


def test_oscillators_too_stiff_for_their_step_end_an_inproc_run_with_an_error(tmp_path, capsys):
    """γ = 1000 diverges under RK4 at a 20 ms step; the module says so, as it does in a zenoh
    run (where its process ends as unusable and the launcher ends the run)."""
    out = tmp_path / "run"
    code = main(["run", "--engine", "inproc", "--no-progress", "--duration", str(2 * RewardConfig.window_s),
                 "--cpg", "gamma=1000", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert "oscillators diverged (NaN/Inf) at tick 2: their settings are too stiff for RK4 at a 20 ms step" in err
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"
