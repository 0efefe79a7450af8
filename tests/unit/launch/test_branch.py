"""A run continued from another run's saved end state computes the same bits as one run straight through."""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
from pathlib import Path

import pytest

from launch.cli import execute_run
from launch.config import WINDOWS_PER_ITERATION, Failure, RunConfig
from launch.experiments import run_trial
from launch.inproc import STATE_FILE, BranchError, load_branch
from launch.recorder import RunRecorder
from reward_broadcaster.core import RewardConfig
from tests.shared import assert_same_run
from world_sim.morphology import load_morphology

PREFIX = RunConfig(robot="type1", learner="spsa", duration_s=10.0, seed=3)


def run(config: RunConfig, out, **options) -> dict:
    return execute_run(config, load_morphology(config.robot), out, show_progress=False, **options)


@pytest.fixture(scope="module")
def prefix(tmp_path_factory):
    out = tmp_path_factory.mktemp("prefix")
    run(PREFIX, out, save_state=True)
    assert (out / STATE_FILE).exists()
    return out


@pytest.mark.parametrize("freeze", [False, True])
def test_a_branch_equals_the_run_straight_through(prefix, tmp_path, freeze):
    longer = dataclasses.replace(PREFIX, duration_s=20.0, failures=(Failure("left", 10.0),), freeze_on_fail=freeze)
    run(longer, tmp_path / "straight")
    summary = run(longer, tmp_path / "branch", branch_from=prefix)
    assert_same_run(tmp_path / "branch", tmp_path / "straight")
    straight = json.loads((tmp_path / "straight" / "summary.json").read_text())
    assert summary["online_velocity_cm_s"] == straight["online_velocity_cm_s"]
    assert summary["windows"] == straight["windows"] == longer.n_windows == 8
    assert branch_of(tmp_path / "branch") == prefix.resolve()


def branch_of(run_dir):
    """The run that config.json's branch_of names, read from the run's directory."""
    return (run_dir / json.loads((run_dir / "config.json").read_text())["branch_of"]).resolve()


def test_branch_of_leads_from_the_run_to_its_source_wherever_the_command_ran(prefix, tmp_path, monkeypatch):
    monkeypatch.chdir(prefix.parent)
    run(dataclasses.replace(PREFIX, duration_s=15.0), tmp_path / "branch", branch_from=Path(prefix.name))
    assert branch_of(tmp_path / "branch") == prefix.resolve()


def test_a_branchs_realtime_factor_counts_only_the_robot_time_it_simulated(prefix, tmp_path, monkeypatch):
    import time

    longer = dataclasses.replace(PREFIX, duration_s=20.0)
    recorder = RunRecorder(tmp_path, {"run": longer.to_dict()}, WINDOWS_PER_ITERATION, longer.reward.measured_s)
    state = load_branch(prefix / STATE_FILE, longer, recorder)
    assert state.tick * longer.control_period_s == PREFIX.duration_s
    window_s = longer.reward.window_s
    recorder.reward(PREFIX.n_windows, PREFIX.duration_s + window_s, 0.1, "plus")  # the branch's first window
    monkeypatch.setattr(time, "perf_counter", lambda: recorder.started + 2.0)  # 2 s of wall time since the start
    assert recorder.close()["realtime_factor"] == pytest.approx(window_s / 2.0)


def test_the_prefix_rows_are_the_saved_runs_rows(prefix, tmp_path):
    run(dataclasses.replace(PREFIX, duration_s=15.0), tmp_path / "branch", branch_from=prefix)
    saved = (prefix / "rewards.csv").read_text().splitlines()
    branch = (tmp_path / "branch" / "rewards.csv").read_text().splitlines()
    assert len(branch) > len(saved) and branch[:len(saved)] == saved


@pytest.mark.parametrize("change, message", [
    ({"seed": 4}, "seed differ"),
    ({"learner": "random"}, "learner differ"),
    ({"failures": (Failure("left", 5.0),)}, r"must be the saved run's \(none\), got left@5"),
    ({"duration_s": 5.0}, "after this run's last tick"),
])
def test_a_branch_that_cannot_continue_the_saved_run_is_refused(prefix, tmp_path, change, message):
    config = dataclasses.replace(PREFIX, **{"duration_s": 20.0, **change})
    with pytest.raises(BranchError, match=message):
        run(config, tmp_path / "branch", branch_from=prefix)


def test_a_branch_names_the_failures_the_saved_run_had_already_locked(tmp_path):
    """The saved world holds them locked: a branch without them would record a config.json
    that neither render nor a rerun could reproduce."""
    failed = dataclasses.replace(PREFIX, failures=(Failure("left", 5.0),))
    run(failed, tmp_path / "prefix", save_state=True)
    longer = dataclasses.replace(failed, duration_s=20.0, failures=(Failure("left", 5.0), Failure("right", 15.0)))
    run(longer, tmp_path / "straight")
    run(longer, tmp_path / "branch", branch_from=tmp_path / "prefix")
    assert_same_run(tmp_path / "branch", tmp_path / "straight")
    for failures in ((), (Failure("right", 5.0),), (Failure("left", 2.5),)):
        with pytest.raises(BranchError, match=r"must be the saved run's \(left@5\)"):
            run(dataclasses.replace(longer, failures=failures), tmp_path / "refused", branch_from=tmp_path / "prefix")


def test_a_saved_state_that_cannot_be_unpickled_is_a_branch_error(prefix, tmp_path):
    """A state saved by another version may name a class this code no longer has."""
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / STATE_FILE).write_bytes(b"cworld_sim.world\nOldWorld\n.")  # a pickle of a class that is gone
    with pytest.raises(BranchError, match="AttributeError"):
        run(dataclasses.replace(PREFIX, duration_s=20.0), tmp_path / "refused", branch_from=stale)


def test_a_state_that_cannot_be_saved_leaves_no_partial_file(tmp_path, monkeypatch):
    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pickle, "dump", full_disk)
    with pytest.raises(OSError, match="No space left"):
        run(dataclasses.replace(PREFIX, duration_s=5.0), tmp_path / "run", save_state=True)
    assert not list((tmp_path / "run").glob("state*"))


def test_only_the_inproc_engine_branches(prefix, tmp_path):
    with pytest.raises(ValueError, match="only the inproc engine"):
        run(dataclasses.replace(PREFIX, engine="zenoh"), tmp_path / "z", branch_from=prefix)


def test_a_sweep_trial_whose_saved_state_is_stale_runs_from_the_start(prefix, tmp_path):
    """A state saved by another version of the code is refused with its version, and a sweep
    trial then runs straight through instead of failing."""
    stale = tmp_path / "stale"
    shutil.copytree(prefix, stale)
    saved = pickle.loads((stale / STATE_FILE).read_bytes())
    (stale / STATE_FILE).write_bytes(pickle.dumps({**saved, "version": -1}))
    longer = dataclasses.replace(PREFIX, duration_s=20.0)
    with pytest.raises(BranchError, match="state version -1"):
        run(longer, tmp_path / "refused", branch_from=stale)
    summary = run_trial(longer, str(tmp_path / "trial"), branch_from=str(stale))
    run(longer, tmp_path / "straight")
    assert summary["status"] == "completed"
    assert_same_run(tmp_path / "trial", tmp_path / "straight")
    assert "branch_of" not in json.loads((tmp_path / "trial" / "config.json").read_text())


def test_a_branch_of_a_run_saved_before_its_first_estimate_keeps_the_theta_header(tmp_path):
    """A one-iteration run is saved before its last window's reward is used, so no θ row had
    been written; the branch's theta.csv must still start with the header."""
    one_iteration = dataclasses.replace(PREFIX, duration_s=2 * RewardConfig.window_s)
    run(one_iteration, tmp_path / "prefix", save_state=True)
    longer = dataclasses.replace(PREFIX, duration_s=4 * RewardConfig.window_s)
    run(longer, tmp_path / "straight")
    run(longer, tmp_path / "branch", branch_from=tmp_path / "prefix")
    assert_same_run(tmp_path / "branch", tmp_path / "straight")
