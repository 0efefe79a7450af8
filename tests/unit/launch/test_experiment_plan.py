"""The experiments' protocol, its scaling, resuming, and the initial-θ hook re-evaluations use."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from launch import experiments as ex
from launch.cli import execute_run
from launch.config import RunConfig, settings_missing_from
from launch.recorder import SWEEP_MANIFEST
from launch.run_stats import read_rewards
from module_agent.learners import SpsaConfig
from module_agent.settings import ControllerSettings, build_controller
from world_sim.morphology import load_morphology


def test_scale_rounds_to_whole_iterations():
    full = ex.Scale(1.0, 4.0)
    assert full.seconds(2000) == 2000 and full.iterations(100) == 100
    assert full.reeval_warmup_s() == 30.0 and full.reeval_s() == 230.0
    tiny = ex.Scale(0.004, 4.0)
    assert tiny.seconds(2000) == 8.0 and tiny.seconds(400) == 4.0 and tiny.seconds(1) == 4.0
    assert tiny.iterations(100) == 1 and tiny.reeval_s() == 34.0
    assert ex.Scale(0.01, 4.0).seconds(4000) == 40.0


def test_the_failure_trials_run_past_the_failure_at_any_scale():
    """Scaled down to one iteration, the failure (at 2000 s) and the run's end (4000 s) would
    fall on the same instant, which no run can take."""
    tiny = ex.Scale(0.001, 5.0)
    trials = [t for t in ex.plan("failure", range(1), tiny, "inproc") if t.experiment == "failure"]
    [failure] = {t.config.failures[0].time_s for t in trials}
    assert failure == 5.0
    assert {t.config.duration_s for t in trials} == {10.0}
    assert ex.failure_run_s(ex.Scale(1.0, 5.0)) == 4000.0


def test_the_protocol_of_each_experiment():
    scale = ex.Scale(1.0, 4.0)
    morphology = ex.plan("morphology", range(10), scale, "inproc")
    assert len(morphology) == 40 + 20  # and random search's best gaits re-evaluated
    by = {(t.condition, t.seed): t.config for t in morphology}
    best_gait = next(t for t in morphology if t.rel_dir == "morphology/reeval-type2-random/seed7")
    assert best_gait.source == "morphology/type2-random/seed7" and best_gait.config.robot == "type2"
    assert best_gait.config.learner == "frozen" and best_gait.config.duration_s == 230.0
    assert by[("type1-spsa", 3)].duration_s == 2000 and by[("type2-random", 9)].duration_s == 8000
    assert by[("type2-spsa", 0)].spsa.perturbation_c == 0.05 and by[("type1-spsa", 0)].spsa.perturbation_c == 0.025
    assert by[("type1-random", 4)].learner == "random" and by[("type1-random", 4)].seed == 4
    failure = {(t.condition, t.seed): t.config for t in ex.plan("failure", range(2), scale, "zenoh")}
    assert sorted({c for c, _ in failure}) == ["left-adapt", "left-noadapt", "spine-adapt", "spine-noadapt"]
    back = failure[("spine-noadapt", 1)]
    assert back.duration_s == 4000 and back.freeze_on_fail and back.engine == "zenoh"
    assert [(f.module, f.time_s) for f in back.failures] == [("spine", 2000.0)]
    assert not failure[("left-adapt", 0)].freeze_on_fail
    terrain = ex.plan("terrain", range(2), scale, "inproc")
    learning = [t for t in terrain if t.source is None]
    assert sorted(t.rel_dir for t in learning) == sorted(
        ["morphology/type1-spsa/seed0", "morphology/type1-spsa/seed1", "terrain/a0.075/seed0",
         "terrain/a0.075/seed1", "terrain/a0.15/seed0", "terrain/a0.15/seed1"])
    reevals = {t.rel_dir: t for t in terrain if t.source is not None}
    assert len(reevals) == 10
    flat_on_rough = reevals["terrain/reeval-a0-on-a0.15/seed1"]
    assert flat_on_rough.source == "morphology/type1-spsa/seed1"
    assert flat_on_rough.config.learner == "frozen" and flat_on_rough.config.world.terrain.amplitude_m == 0.15
    assert flat_on_rough.config.duration_s == 230.0
    assert len(ex.plan("all", range(2), scale, "inproc")) == 8 + 4 + 8 + 4 + 10  # the a = 0 runs are the morphology ones


def test_inproc_failure_trials_continue_from_the_type1_learning_trials():
    scale = ex.Scale(1.0, 4.0)
    trials = {t.rel_dir: t for t in ex.plan("all", range(2), scale, "inproc")}
    assert {d for d, t in trials.items() if t.save_state} == {"morphology/type1-spsa/seed0", "morphology/type1-spsa/seed1"}
    assert trials["failure/spine-noadapt/seed1"].branch_of == "morphology/type1-spsa/seed1"
    assert all(t.branch_of is None and not t.save_state for t in ex.plan("all", range(2), scale, "zenoh"))


def test_the_failure_experiment_alone_runs_the_trials_it_continues_from():
    scale = ex.Scale(1.0, 4.0)
    trials = {t.rel_dir: t for t in ex.plan("failure", range(2), scale, "inproc")}
    assert {d for d, t in trials.items() if t.save_state} == {"morphology/type1-spsa/seed0", "morphology/type1-spsa/seed1"}
    branched = [t for t in trials.values() if t.experiment == "failure"]
    assert len(branched) == 8 and all(t.branch_of in trials for t in branched)
    assert all(t.experiment == "failure" for t in ex.plan("failure", range(2), scale, "zenoh"))


def test_learning_settings_are_the_run_commands_defaults():
    config = ex.make_config("inproc", seed=2)
    assert config.spsa.gain_a == SpsaConfig().gain_a and config.spsa.max_step == SpsaConfig().max_step
    assert config.reward == RunConfig().reward and config.world == RunConfig().world
    with pytest.raises(AttributeError, match="no option 'nonsense'"):
        ex.make_config("inproc", nonsense=1)


def test_config_round_trips_through_config_json():
    config = dataclasses.replace(ex.failure_trials(range(1), ex.Scale(0.01, 4.0), "zenoh")[0].config,
                                 initial_theta={"spine": (0.1,) * 9})
    assert ex.run_config_from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_settings_an_older_config_json_lacks_are_named():
    recorded = json.loads(json.dumps(RunConfig(seed=3).to_dict()))
    assert settings_missing_from(recorded) == []
    del recorded["world"]["physics"]["bounce_speed_m_s"], recorded["freeze_on_fail"]
    assert settings_missing_from(recorded) == ["freeze_on_fail", "world.physics.bounce_speed_m_s"]
    assert ex.run_config_from_dict(recorded) == RunConfig(seed=3)  # filled with today's defaults


def test_a_finished_trial_with_other_settings_is_refused(tmp_path):
    config = RunConfig(duration_s=4.0)
    execute_run(config, load_morphology("type1"), tmp_path / "run", show_progress=False)
    assert ex.is_completed(tmp_path / "run")
    ex.check_same_settings(tmp_path / "run", dataclasses.replace(config, engine="zenoh"))  # same bits
    with pytest.raises(ex.ExperimentError, match="duration_s differ"):
        ex.check_same_settings(tmp_path / "run", dataclasses.replace(config, duration_s=8.0))
    assert not ex.is_completed(tmp_path / "missing")
    for damaged in ("{", '{"run": []}'):  # a run its disk damaged, or a hand
        (tmp_path / "run" / "config.json").write_text(damaged)
        with pytest.raises(ex.ExperimentError, match="has a summary but no readable config.json"):
            ex.check_same_settings(tmp_path / "run", config)


def test_manifest_keeps_one_scale_per_directory(tmp_path):
    ex.write_manifest(tmp_path, ex.Scale(0.5, 4.0))
    ex.write_manifest(tmp_path, ex.Scale(0.5, 4.0))
    assert ex.read_scale(tmp_path) == ex.Scale(0.5, 4.0)
    with pytest.raises(ex.ExperimentError, match="--duration-scale 0.5, not 1.0; give --duration-scale 0.5 to go on"):
        ex.write_manifest(tmp_path, ex.Scale(1.0, 4.0))


def test_initial_theta_starts_each_named_learner_there():
    theta = tuple(np.linspace(0.1, 0.9, 9))
    settings = ControllerSettings("spsa", 0, 100, 0.02, initial_theta={"front": theta})
    assert build_controller("front", ["spine"], settings).learner.theta.tolist() == list(theta)
    assert build_controller("hind", ["spine"], settings).learner.theta.tolist() == [0.5] * 9
    # the zenoh engine serves the settings as JSON
    served = ControllerSettings.from_dict(json.loads(json.dumps(settings.to_dict())))
    assert build_controller("front", ["spine"], served).learner.theta.tolist() == list(theta)
    with pytest.raises(ValueError, match="theta must"):
        build_controller("front", [], ControllerSettings("frozen", 0, 100, 0.02, initial_theta={"front": (2.0,) * 9}))


def test_a_frozen_run_from_a_final_theta_keeps_it(tmp_path):
    learned = tmp_path / "learned"
    execute_run(RunConfig(duration_s=8.0), load_morphology("type1"), learned, show_progress=False)
    theta = ex.final_theta(learned)
    assert set(theta) == {"spine", "front", "hind", "left", "right"}
    trial = ex.Trial("terrain", "reeval", 0, RunConfig(learner="frozen", duration_s=4.0), source="learned")
    resolved = ex.resolve(trial, tmp_path)
    assert resolved.config.initial_theta == theta
    execute_run(resolved.config, load_morphology("type1"), tmp_path / "reeval", show_progress=False)
    assert ex.final_theta(tmp_path / "reeval") == theta


def test_a_module_without_a_row_of_the_last_iteration_is_reevaluated_at_its_latest_theta(tmp_path):
    """The zenoh engine writes no row for a module that died or hung; a re-evaluation must
    not start it at the midpoint 0.5."""
    learned = tmp_path / "learned"
    execute_run(RunConfig(duration_s=10.0), load_morphology("type1"), learned, show_progress=False)
    lines = (learned / "theta.csv").read_text().splitlines(keepends=True)
    (learned / "theta.csv").write_text("".join(line for line in lines if not line.startswith("2,10.0,left,")))
    earlier_left = next(line for line in lines if line.startswith("1,5.0,left,")).strip().split(",")[3:]
    theta = ex.final_theta(learned)
    assert set(theta) == {"spine", "front", "hind", "left", "right"}
    assert theta["left"] == tuple(float(v) for v in earlier_left) != theta["front"]


LEARNED_TYPE1_GAIT = {
    "front": (0.460, 0.348, 0.822, 0.581, 0.835, 0.320, 0.856, 0.632, 0.804),
    "hind": (0.281, 0.441, 0.561, 0.656, 0.913, 0.089, 0.027, 0.170, 0.494),
    "left": (0.379, 0.191, 0.338, 0.736, 0.500, 0.192, 0.568, 0.753, 0.013),
    "right": (0.442, 0.597, 0.300, 0.328, 0.236, 0.737, 0.466, 0.310, 0.987),
    "spine": (0.714, 0.947, 0.075, 0.911, 0.282, 0.551, 0.650, 0.505, 0.084),
}
"""Type 1's θ after 2000 s of SPSA with seed 0 (rounded to 3 digits): about 24 cm/s."""


def test_a_reevaluation_counts_only_after_the_start_from_rest(tmp_path):
    """A learned gait started from rest needs many windows to reach its speed (its motor
    oscillators grow from nearly nothing); the counted part of a re-evaluation starts after."""
    warmup = ex.Scale(1.0, 5.0).reeval_warmup_s()
    config = RunConfig(learner="frozen", duration_s=warmup + 40.0, initial_theta=LEARNED_TYPE1_GAIT)
    execute_run(config, load_morphology("type1"), tmp_path, show_progress=False)
    _, t, reward = read_rewards(tmp_path)
    steady = reward[t > warmup + 20.0 + 1e-6].mean()
    assert reward[(t > 5.0 + 1e-6) & (t <= 10.0 + 1e-6)].mean() < 0.8 * steady
    assert reward[(t > warmup + 1e-6) & (t <= warmup + 10.0 + 1e-6)].mean() > 0.9 * steady


@pytest.mark.parametrize("manifest, problem", [
    ("{not json", "is not valid JSON"),
    ("[1]", "is not an experiment manifest (no duration_scale, iteration_s)"),
    ('{"duration_scale": null, "iteration_s": 5.0}', "is not an experiment manifest (duration_scale null is no "
                                                      "positive number)"),
    ('{"duration_scale": 1, "iteration_s": true}', "is not an experiment manifest (iteration_s true is no "
                                                    "positive number)"),
    ('{"duration_scale": 1, "iteration_s": 5.0, "experiments": ["morphology", "dance"]}',
     'is not an experiment manifest (experiments ["morphology", "dance"] is no list of morphology'),
])
def test_an_out_dir_whose_manifest_no_sweep_wrote_is_refused(tmp_path, manifest, problem):
    (tmp_path / ex.SWEEP_MANIFEST).write_text(manifest)
    with pytest.raises(ex.ExperimentError, match=re.escape(f"{tmp_path / ex.SWEEP_MANIFEST} {problem}")):
        ex.run_experiment("morphology", 1, 1, "inproc", tmp_path, report_only=True)


def test_an_out_dir_another_sweep_is_writing_is_refused(tmp_path):
    with ex.sweep_lock(tmp_path):
        with pytest.raises(ex.ExperimentError, match="another sweep is writing"):
            ex.run_experiment("morphology", 1, 1, "inproc", tmp_path, scale_factor=0.001)
    assert list(tmp_path.iterdir()) == []
    with ex.sweep_lock(tmp_path):  # free again once the other sweep has ended
        pass


def test_a_report_of_an_experiment_the_directory_does_not_hold_is_refused(tmp_path):
    """Not a report with empty rows and a blank figure for trials that never ran."""
    ex.write_manifest(tmp_path, ex.Scale.for_defaults(0.001), ("morphology", "terrain"))
    with pytest.raises(ex.ExperimentError, match=re.escape(
            f"{tmp_path} holds no failure experiment (it holds: morphology, terrain); run `roombots experiment "
            "failure` into it first")):
        ex.run_experiment("failure", 1, 1, "inproc", tmp_path, report_only=True)
    assert not (tmp_path / "report.md").exists() and not (tmp_path / "failure.png").exists()


def test_a_report_is_not_rebuilt_while_a_sweep_is_writing_the_directory(tmp_path):
    ex.write_manifest(tmp_path, ex.Scale.for_defaults(0.001), ("morphology",))
    with ex.sweep_lock(tmp_path):
        with pytest.raises(ex.ExperimentError, match="another sweep is writing .*; its report is rebuilt when it ends"):
            ex.run_experiment("morphology", 1, 1, "inproc", tmp_path, report_only=True)
    assert not (tmp_path / "report.md").exists()


def test_an_out_dir_that_holds_a_run_is_refused(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(ex.ExperimentError, match="holds a run, not a sweep"):
        ex.run_experiment("morphology", 1, 1, "inproc", tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]


def test_a_scale_whose_durations_cannot_run_is_refused_before_the_directory_is_committed_to_it(tmp_path):
    """Type 2's 8000 s at --duration-scale 1e6 is past the longest run; a manifest of that
    scale would have refused every later sweep into the directory at another."""
    with pytest.raises(ex.ExperimentError, match=r"--duration-scale 1e\+06: --duration must be at most"):
        ex.run_experiment("morphology", 1, 1, "inproc", tmp_path / "sweep", scale_factor=1e6)
    assert not (tmp_path / "sweep" / SWEEP_MANIFEST).exists()


def test_an_out_dir_that_cannot_be_a_directory_is_refused(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    with pytest.raises(ex.ExperimentError, match="is a file, not a directory"):
        ex.run_experiment("morphology", 1, 1, "inproc", a_file)
    with pytest.raises(ex.ExperimentError, match="cannot make the directory: Not a directory"):
        ex.run_experiment("morphology", 1, 1, "inproc", a_file / "sweep")


class FakeBar:
    """tqdm as run_trials uses it; shown: (trials done, counts) each time the bar is drawn: on
    a refresh, as the counts are set unless without one, and on an update if its interval
    has passed (``draws_on_update``: always, or never)."""

    last: FakeBar | None = None
    """The bar the latest sweep drew."""
    draws_on_update = True

    def __init__(self, total, initial, **_):
        self.total, self.n, self.shown, self.counts = total, initial, [], None
        FakeBar.last = self

    def update(self, n):
        self.n += n
        if self.draws_on_update:
            self.refresh()
        return self.draws_on_update  # tqdm's: whether it drew

    def refresh(self):
        if self.counts is not None:
            self.shown.append((self.n, self.counts))

    def set_postfix_str(self, text, refresh=True):
        self.counts = text
        if refresh:
            self.refresh()

    def close(self):
        pass


@pytest.fixture
def sweep_in_threads(monkeypatch):
    """run_trials with its pool in threads and its bar a FakeBar; the trials are run by the
    function the test passes (config, run_dir, branch_from, save_state -> summary)."""
    from concurrent.futures import ThreadPoolExecutor

    import tqdm

    monkeypatch.setattr(tqdm, "tqdm", FakeBar)
    monkeypatch.setattr(ex, "ProcessPoolExecutor", lambda max_workers, **_: ThreadPoolExecutor(max_workers))
    monkeypatch.setattr(ex, "resolve", lambda trial, out_dir: trial)

    def sweep(trials, out_dir, jobs, run_trial):
        monkeypatch.setattr(ex, "run_trial", run_trial)
        return ex.run_trials(trials, out_dir, jobs=jobs, show_progress=True)

    return sweep


FIRST = ex.Trial("morphology", "type1-spsa", 0, RunConfig())
BRANCH = ex.Trial("failure", "left-adapt", 0, RunConfig(), branch_of=FIRST.rel_dir)


@pytest.mark.parametrize("draws_on_update", [True, False], ids=["interval-passed", "within-interval"])
def test_the_progress_bar_accounts_for_every_trial_when_it_shows_its_counts(draws_on_update, tmp_path, sweep_in_threads,
                                                                              monkeypatch):
    """done + running + queued = all trials, each time the bar is drawn: the counts are shown
    after the new trials are handed to the pool, count those waiting for the trial they
    continue, and leave out a trial that ends as the bar counts it done (the bar showed
    "6/12, running 1, queued 6" for a moment); a trial's end is drawn at once, also within
    tqdm's interval (or the bar shows the old counts until its next draw)."""
    monkeypatch.setattr(FakeBar, "draws_on_update", draws_on_update)
    import threading
    import time

    gate = threading.Semaphore(0)

    def run_trial(config, run_dir, branch_from, save_state):
        assert gate.acquire(timeout=60)  # the trials end one by one, as the test lets them
        return {"status": "completed"}

    trials = [FIRST, *(ex.Trial("morphology", f"type1-c{k}", 0, RunConfig()) for k in range(3)), BRANCH]

    def end_trials_one_by_one():
        for _ in trials:
            gate.release()
            time.sleep(0.3)

    releaser = threading.Thread(target=end_trials_one_by_one)
    releaser.start()
    result = sweep_in_threads(trials, tmp_path, 2, run_trial)
    releaser.join()
    assert len(result.completed) == len(trials)
    shown = FakeBar.last.shown
    assert shown[0] == (0, "running 2, queued 3, failed 0")
    assert shown[-1] == (len(trials), "running 0, queued 0, failed 0"), "the last trial's end is shown too"
    assert {done for done, _ in shown} >= set(range(1, len(trials) + 1)), "each trial's end is drawn"
    for done, text in shown:
        running, queued = (int(word) for word in re.findall(r"(?:running|queued) (\d+)", text))
        assert done + running + queued == len(trials), shown


def test_a_branch_whose_trial_saved_no_state_runs_from_the_start_with_a_warning(tmp_path, sweep_in_threads, caplog):
    """The state may have been deleted, or its trial run by a version that saved none: the
    same bits, but the whole first part run again, which the user should know."""
    branched_from = []

    def run_trial(config, run_dir, branch_from, save_state):
        branched_from.append(branch_from)
        return {"status": "completed"}

    result = sweep_in_threads([FIRST, BRANCH], tmp_path, 1, run_trial)
    assert len(result.completed) == 2 and branched_from == [None, None]
    assert [(r.levelname, r.getMessage()) for r in caplog.records] == [
        ("WARNING", f"{BRANCH.rel_dir} runs from the start: {FIRST.rel_dir} saved no state ({ex.STATE_FILE})")]


def test_the_trials_of_a_worker_that_died_run_again_and_one_that_dies_again_fails(tmp_path, sweep_in_threads):
    """A dead worker breaks the pool, and every trial in it fails with BrokenProcessPool: each
    runs again in a new pool, and its dependants wait for it. One whose worker dies each time
    it runs fails once MAX_WORKER_DEATHS is reached; the others go on."""
    from collections import Counter
    from concurrent.futures.process import BrokenProcessPool
    from pathlib import Path

    killer = ex.Trial("morphology", "type1-c0", 0, RunConfig())
    other = ex.Trial("morphology", "type1-c1", 0, RunConfig())
    runs = Counter()

    def run_trial(config, run_dir, branch_from, save_state):
        rel_dir = Path(run_dir).relative_to(tmp_path).as_posix()
        runs[rel_dir] += 1
        if rel_dir == killer.rel_dir or (rel_dir == FIRST.rel_dir and runs[rel_dir] == 1):
            raise BrokenProcessPool("A process in the process pool was terminated abruptly")
        return {"status": "completed"}

    result = sweep_in_threads([FIRST, killer, other, BRANCH], tmp_path, 1, run_trial)
    assert sorted(result.completed) == sorted([FIRST.rel_dir, other.rel_dir, BRANCH.rel_dir])
    assert result.failed == {killer.rel_dir: f"its worker died {ex.MAX_WORKER_DEATHS} times (A process in the process "
                                             "pool was terminated abruptly)"}
    assert runs == {FIRST.rel_dir: 2, killer.rel_dir: ex.MAX_WORKER_DEATHS, other.rel_dir: 1, BRANCH.rel_dir: 1}
    assert FakeBar.last.n == 4


def test_a_source_whose_theta_cannot_be_read_fails_its_dependant_only(tmp_path, sweep_in_threads, monkeypatch):
    """A source's theta.csv damaged in a way its completion check does not see (a value that is
    no number): the re-evaluation that reads it fails with the reason, and the sweep goes on (the
    error went up out of run_trials, and no later trial ran). Its report then stops at the
    damaged run, naming it, as README says."""
    reeval = ex.Trial("morphology", "reeval-type1-spsa", 0, RunConfig(learner="frozen"), source=FIRST.rel_dir)
    other = ex.Trial("morphology", "type1-c1", 0, RunConfig())
    why = f"{tmp_path / FIRST.rel_dir / 'theta.csv'} cannot be read (ValueError: could not convert string to float: 'x')"

    def resolve(trial, out_dir):
        if trial.source is not None:
            raise ex.ExperimentError(why)
        return trial

    monkeypatch.setattr(ex, "resolve", resolve)
    result = sweep_in_threads([FIRST, reeval, other], tmp_path, 1, lambda *_: {"status": "completed"})
    assert sorted(result.completed) == sorted([FIRST.rel_dir, other.rel_dir])
    assert result.failed == {reeval.rel_dir: why}
    assert FakeBar.last.n == 3 and FakeBar.last.shown[-1] == (3, "running 0, queued 0, failed 1")
