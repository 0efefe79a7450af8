"""The report's definitions: gait classes, hip phases, convergence time, statistics, verdicts,
the package versions it names."""

from __future__ import annotations

import math

import numpy as np
import pytest

from launch.gaits import classify_gait, gait_of, hip_phase_rad, leg_places
from launch.recorder import FALL_SPILL_S
from launch.report import Row, _settings_line, collect, paper_rows, render_report, versions_line
from launch.experiments import Scale, reeval_condition
from launch.run_stats import (Condition, Run, best_upright_reward, best_window_turned, convergence_time, mean_std,
                              moving_average, welch_p)

PI = math.pi


def phases(fl, fr, hl, hr):
    return {"FL": fl, "FR": fr, "HL": hl, "HR": hr}


@pytest.mark.parametrize("legs, gait", [
    (phases(0, PI, PI, 0), "trot"),           # diagonals (FL, HR), (FR, HL) together, pairs opposite
    (phases(1.0, 1.0 + PI, 1.0 + PI, 1.0), "trot"),
    (phases(0, PI, 0, PI), "pace"),           # lateral pairs
    (phases(0, 0, PI, PI), "bound"),          # front pair, hind pair
    (phases(0, 0, 0, 0), "other"),            # pronk: all in phase
    (phases(0, PI / 2, PI, 3 * PI / 2), "other"),  # a walk-like sequence
    (phases(-3.0, 0.1, 0.3, 3.1), "trot"),    # wrapping: −3.0 and 3.1 are 0.18 rad apart
])
def test_gait_classes(legs, gait):
    assert classify_gait(legs) == gait


def test_gait_tolerance_is_a_quarter_period():
    assert classify_gait(phases(0, PI, PI - 0.7, 0.7)) == "trot"
    assert classify_gait(phases(0, PI, PI - 0.8, 0.8)) == "other"  # the pairs drift apart by > π/4
    assert classify_gait(phases(0, PI, PI - 0.7, 0.7), tolerance_rad=0.5) == "other"


def test_hip_phase_is_minus_theta_cm_of_motor_one():
    theta = np.full(9, 0.5)
    assert hip_phase_rad(theta) == 0.0
    theta[1] = 0.75  # θ_cm = −π + 2π·0.75 = π/2: the motor lags the clock by π/2
    assert hip_phase_rad(theta) == pytest.approx(-PI / 2)
    theta[4] = 0.0  # other motors do not count
    assert hip_phase_rad(theta) == pytest.approx(-PI / 2)
    theta[1] = 0.0  # θ_cm = −π ≡ π
    assert abs(hip_phase_rad(theta)) == pytest.approx(PI)


def test_leg_places_come_from_the_morphology():
    assert leg_places("type2") == {"FL": "fl", "FR": "fr", "HL": "hl", "HR": "hr"}
    type1 = leg_places("type1")
    assert sorted(type1.values()) == ["front", "hind", "left", "right"]
    # whatever the rotation, opposite legs of the diamond are a trot's diagonal pairs
    assert {frozenset((type1["FL"], type1["HR"])), frozenset((type1["FR"], type1["HL"]))} == {
        frozenset(("front", "hind")), frozenset(("left", "right"))}
    assert type1 == {"FL": "left", "FR": "front", "HL": "hind", "HR": "right"}  # left sits at the front half
    assert leg_places("no-such-robot.json") is None


def gait_with_phases(robot, scaled: dict[str, float], locked: frozenset[str] = frozenset()) -> tuple[str, dict[str, float]]:
    theta = {m: np.full(9, 0.5) for m in (*leg_places(robot).values(), "spine")}
    for module, value in scaled.items():
        theta[module][1] = value
    return gait_of(robot, theta, locked)


def test_type1_diamond_trot_moves_front_with_hind_and_left_with_right():
    gait, relative = gait_with_phases("type1", {"front": 0.5, "hind": 0.5, "left": 0.0, "right": 0.0})
    assert gait == "trot"
    assert relative["FL"] == 0.0 and relative["HR"] == pytest.approx(0.0)  # left, right
    assert abs(relative["FR"]) == pytest.approx(PI)  # front
    assert gait_with_phases("type1", {"front": 0.5, "left": 0.5, "hind": 0.0, "right": 0.0})[0] == "bound"
    assert gait_with_phases("type1", {"left": 0.5, "hind": 0.5, "front": 0.0, "right": 0.0})[0] == "pace"


def test_a_robot_with_a_locked_leg_has_no_gait_class_whatever_the_leg_s_phase():
    trot = {"front": 0.5, "hind": 0.5, "left": 0.0, "right": 0.0}
    assert gait_with_phases("type1", trot)[0] == "trot"
    assert gait_with_phases("type1", trot, frozenset({"left"})) == ("n/a", {})
    assert gait_with_phases("type1", trot, frozenset({"spine"}))[0] == "trot"  # the legs still swing


def test_type2_legs_and_unknown_robots():
    assert gait_with_phases("type2", {"fl": 0.5, "hr": 0.5, "fr": 0.0, "hl": 0.0})[0] == "trot"
    assert gait_of("my_robot.json", {})[0] == "n/a"


def test_convergence_time_is_the_first_full_window_reaching_ninety_percent_of_the_final_average():
    t = np.arange(1, 11) * 4.0
    v = np.array([0, 0, 0, 10, 10, 10, 10, 10, 10, 10], dtype=float)
    # window 2: averages 0, 0, 5, 10, ...; final 10; first ≥ 9 is the window ending at sample 5
    assert convergence_time(t, v, 2) == 20.0
    assert convergence_time(t, v, 1) == 16.0
    assert convergence_time(t, v, 4) == 28.0  # windows ending at 4..: 2.5, 5, 7.5, 10
    assert convergence_time(t, np.linspace(0, 1, 10), 1) == 40.0  # 0.889 < 0.9: only the last sample
    assert math.isnan(convergence_time(t[:3], v[:3], 4))


def test_convergence_time_with_noise_and_a_flat_series():
    t = np.arange(1, 301) * 4.0
    v = np.ones(300)
    assert convergence_time(t, v, 100) == t[99]  # a flat series has converged once the window is full
    assert convergence_time(t, np.zeros(300), 100) == t[99]  # also at 0: a robot that never moved
    rng = np.random.default_rng(0)
    ramp = np.minimum(np.arange(300) / 100, 1.0) + rng.normal(0, 0.01, 300)
    assert 4.0 * 150 <= convergence_time(t, ramp, 100) <= 4.0 * 200


def test_moving_average_is_trailing_with_a_short_start():
    assert moving_average(np.array([1.0, 3.0, 5.0, 7.0]), 2).tolist() == [1.0, 2.0, 4.0, 6.0]
    assert moving_average(np.array([2.0, 4.0]), 10).tolist() == [2.0, 3.0]


def test_statistics_need_two_trials():
    assert mean_std([1.0, 3.0]) == (2.0, pytest.approx(math.sqrt(2)), 2)
    mean, std, n = mean_std([5.0])
    assert (mean, n) == (5.0, 1) and math.isnan(std)
    assert mean_std([])[2] == 0
    assert math.isnan(welch_p([1.0], [2.0, 3.0]))
    assert welch_p([1.0, 1.1, 0.9], [5.0, 5.2, 4.8]) < 0.001


def test_welch_p_does_not_pool_the_variances_of_groups_of_unequal_size_and_spread():
    """The report's P-values compare conditions of different spreads (random search's best
    gaits against SPSA's): Welch's test, whose degrees of freedom come from each group's own
    variance. The value is computed here by the Welch–Satterthwaite formula; pooling the
    variances (Student's test) would give 0.14 for these groups instead of 0.052."""
    from scipy import stats

    a = [1.0, 1.4, 0.7, 1.2, 0.9]
    b = [2.1, 0.3, 3.5, 1.8, -0.4, 2.9, 1.1, 2.6, 3.8, 2.4]
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    t = (np.mean(a) - np.mean(b)) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    expected = 2 * stats.t.sf(abs(t), df)
    assert welch_p(a, b) == pytest.approx(expected, rel=1e-9)
    assert welch_p(a + [math.nan], b) == pytest.approx(expected, rel=1e-9)  # a trial without the number
    assert 0.05 < expected < 0.06


def test_rows_format_ours_and_say_plainly_how_they_compare():
    assert Row("s", "q", 30.7, "30.7", "velocity", [30.0, 31.0, 30.5]).verdict() == "agrees"
    low = Row("s", "q", 30.7, "30.7", "velocity", [10.0, 11.0, 10.5])
    assert low.ours() == "10.50 ± 0.50" and low.verdict() == "lower"
    assert Row("s", "q", 20.0, "20", "velocity", [30.0, 31.0, 29.0]).verdict() == "higher"
    assert Row("s", "q", 30.7, "30.7", "velocity", [12.0]).ours() == "12.00"
    assert Row("s", "q", 30.7, "30.7", "velocity", []).verdict() == "n/a"
    assert Row("s", "q", None, "—", "velocity", [3.0, 4.0]).verdict() == "—"
    assert Row("s", "q", 600.0, "≈ 600", "time", [850.0, 880.0, 870.0]).verdict() == "agrees"  # 50 % for times
    # Two trials' spread is no standard error: 22 ± 18 "agreed" with 23.1 at --trials 2.
    assert Row("s", "q", 23.1, "23.1", "snr", [9.6, 34.6]).verdict() == "too few trials"
    assert Row("s", "q", 0.33, "0.33", "p", [0.4, 1.0], n=2).verdict() == "too few trials"
    assert Row("s", "q", 0.33, "0.33", "p", [0.4, 1.0], n=3).verdict() == "agrees (not significant)"
    assert Row("s", "q", 4.88e-7, "4.88e-07", "p", [1e-5, 8.0]).verdict() == "agrees (significant)"
    assert Row("s", "q", 0.33, "0.33", "p", [0.01, 2.0]).verdict() == "differs: significant here"
    assert Row("s", "q", 0.00063, "0.00063", "p", [0.2, 1.0]).verdict() == "differs: not significant here"
    assert Row("s", "q", 0.33, "0.33", "p", [0.2, -1.0]).verdict() == "agrees (not significant)"
    assert Row("s", "q", 0.33, "0.33", "p", [math.nan, math.nan]).ours() == "n/a"
    assert Row("s", "q", 0.33, "0.33", "p", [math.nan, math.nan]).verdict() == "n/a"
    gaits = Row("s", "q", None, "all trot-like", "gait", ["trot", "pace"])
    assert gaits.ours() == "1/2 trot" and gaits.verdict() == "differs"
    assert Row("s", "q", None, "—", "share", [True, False, True]).ours() == "2/3"
    assert Row("s", "q", None, "—", "share", [True, False, True]).count() == "3"
    assert Row("s", "q", None, "—", "share", []).verdict() == "n/a"


def run_with_turns(turns_s, settle_s: float = 0.0):
    rewards = np.array([0.05, 0.20, 0.10, 0.08])  # the best window is window 1: (2.5 s, 5 s]
    return Run("r", {"reward": {"window_s": 2.5, "settle_s": settle_s}}, 2.5 * np.arange(1, 5), rewards, {},
               None if turns_s is None else np.array(turns_s))


def test_a_best_window_is_flagged_when_the_robot_turned_over_in_it():
    assert best_window_turned(run_with_turns([4.0])) is True
    assert best_window_turned(run_with_turns([5.0])) is True  # the window's last tick
    assert best_window_turned(run_with_turns([5.0 + FALL_SPILL_S])) is True  # a fall recorded as it ends
    assert best_window_turned(run_with_turns([2.5, 6.5])) is False  # the windows before and after
    assert best_window_turned(run_with_turns([])) is False
    assert best_window_turned(run_with_turns(None)) is None  # recorded before runs recorded turns


def test_a_fall_in_a_windows_unmeasured_settle_is_not_flagged():
    assert best_window_turned(run_with_turns([3.0], settle_s=1.0)) is False  # window 1 measures (3.5 s, 5 s]
    assert best_window_turned(run_with_turns([4.0], settle_s=1.0)) is True
    assert best_upright_reward(run_with_turns([3.0], settle_s=1.0)) == 0.20


def test_the_best_upright_reward_skips_the_windows_that_score_a_fall():
    assert best_upright_reward(run_with_turns([4.0])) == 0.10  # window 1 scored a fall
    assert best_upright_reward(run_with_turns([4.0, 6.0])) == 0.08  # and window 2
    assert best_upright_reward(run_with_turns([])) == 0.20
    assert math.isnan(best_upright_reward(run_with_turns(None)))  # recorded before runs recorded turns
    assert math.isnan(best_upright_reward(run_with_turns([1.0, 4.0, 6.0, 9.0])))  # no window without one


def runs_with_versions(*mujoco_versions: str) -> dict:
    condition = Condition("morphology", "type1-spsa")
    condition.runs = [Run("r", {}, np.zeros(0), np.zeros(0), {}, versions={"mujoco": v, "numpy": "2.4.6"})
                      for v in mujoco_versions]
    return {("morphology", "type1-spsa"): condition}


def test_the_report_names_the_package_versions_and_counts_trials_that_ran_with_others():
    assert versions_line(runs_with_versions("4.0.1", "4.0.1")) == "Packages: mujoco 4.0.1, numpy 2.4.6."
    assert versions_line(runs_with_versions("4.0.1", "4.1.0", "4.0.1")) == (
        "Packages differ between trials: mujoco 4.0.1, numpy 2.4.6 (2 trials); mujoco 4.1.0, numpy 2.4.6 (1 trial).")
    assert versions_line({}) == ""
    unrecorded = runs_with_versions("4.0.1")
    unrecorded[("morphology", "type1-spsa")].runs[0].versions = {}
    assert versions_line(unrecorded) == ""  # a run whose config.json has no versions


def test_a_p_value_row_counts_the_trials_its_test_used():
    """A trial without the quantity (NaN: a run without posture data has no upright maximum)
    is left out of the test, and so of the row's n."""
    spsa = Condition("morphology", "type1-spsa", rows=[{"online_cm_s": v, "gait": "trot"} for v in (25.0, 26.0, 27.0)])
    random = Condition("morphology", "type1-random", rows=[
        {"max_cm_s": 15.0, "max_upright_cm_s": 15.0, "gait": "trot"},
        {"max_cm_s": 16.0, "max_upright_cm_s": math.nan, "gait": "trot"},
        {"max_cm_s": 14.0, "max_upright_cm_s": 14.0, "gait": "trot"}])
    rows = {row.quantity: row for row in paper_rows({("morphology", "type1-spsa"): spsa,
                                                     ("morphology", "type1-random"): random}, Scale(1.0, 5.0))}
    assert rows["Type 1 P, SPSA online vs random search maximum"].n == 3
    assert rows["Type 1 P, SPSA online vs random search maximum without a fall (not in the paper)"].n == 2


def test_the_curves_leave_out_an_iteration_with_a_window_missing():
    """Windows 0–7 with window 3 lost: iterations 0, 2 and 3, each the mean of its own two windows."""
    from launch.run_stats import best_so_far, per_iteration

    window = np.array([0, 1, 2, 4, 5, 6, 7])
    reward = np.array([0.1, 0.1, 0.9, 0.3, 0.3, 0.5, 0.7])
    run = Run("r", {}, 2.5 * (window + 1), reward, {}, window=window)
    assert run.iterations == 3
    t, v = per_iteration(run)
    np.testing.assert_allclose(t, [5.0, 15.0, 20.0])
    np.testing.assert_allclose(v, [0.1, 0.3, 0.6])
    t_best, best = best_so_far(run)
    np.testing.assert_allclose(t_best, [5.0, 15.0, 20.0])
    np.testing.assert_allclose(best, [0.1, 0.9, 0.9])


def test_the_rows_name_the_intervals_they_were_measured_over():
    """At the paper's scale, the paper's intervals; scaled down, the scaled ones."""
    conditions = {("morphology", "type1-spsa"): Condition("morphology", "type1-spsa"),
                  ("failure", "spine-adapt"): Condition("failure", "spine-adapt")}
    full = {row.quantity for row in paper_rows(conditions, Scale(1.0, 5.0))}
    assert "Type 1 SPSA online velocity, 1600–2000 s, the paper's iterations 400–500 (cm/s)" in full
    assert "Back (spine) failure: after, 3000–4000 s, adaptation (cm/s)" in full
    scaled = {row.quantity for row in paper_rows(conditions, Scale(0.01, 5.0))}
    assert "Type 1 SPSA online velocity, 15–20 s, for the paper's 1600–2000 s, the paper's iterations 400–500 (cm/s)" in scaled
    assert "Back (spine) failure: before, 15–20 s, for the paper's 1600–2000 s (cm/s)" in scaled
    assert "Back (spine) failure: after, 30–40 s, for the paper's 3000–4000 s, adaptation (cm/s)" in scaled


def test_the_settings_line_names_the_engines_the_trials_ran_on_and_each_robots_c():
    config = {"learner": "spsa", "engine": "zenoh", "robot": "type1", "reward": {"window_s": 2.5, "settle_s": 0.0},
              "spsa": {"gain_a": 0.03, "perturbation_c": 0.025, "max_step": 0.05}}
    type2 = {**config, "robot": "type2", "spsa": {**config["spsa"], "perturbation_c": 0.05}}
    conditions = {("morphology", "type2-spsa"): Condition("morphology", "type2-spsa"),
                  ("morphology", "type1-spsa"): Condition("morphology", "type1-spsa")}
    conditions["morphology", "type2-spsa"].runs = [Run("r", type2, np.zeros(0), np.zeros(0), {})]
    conditions["morphology", "type1-spsa"].runs = [Run("r", {**config, "engine": engine}, np.zeros(0), np.zeros(0), {})
                                                   for engine in ("zenoh", "inproc")]
    line = _settings_line(conditions)
    assert "c = 0.05 (type2), 0.025 (type1), ε = 0.05" in line
    assert line.endswith("settle 0 s; engine inproc, zenoh (the two engines compute the same bits).")


@pytest.mark.parametrize("factor, warned", [(1.0, False), (0.01, True)])
def test_a_shortened_sweeps_report_says_its_verdicts_are_against_full_length_runs(tmp_path, factor, warned):
    report = render_report(tmp_path, {}, Scale(factor, 5.0), ())
    assert ("The verdicts compare these shortened runs with the paper's full-length ones" in report) == warned


@pytest.mark.parametrize("damage", ["a row that is no row", "no config.json", "a config.json of no settings",
                                    "a rewards.csv cut on a line boundary"])
def test_a_damaged_trial_is_named_and_stops_the_report(tmp_path, damage):
    """Leaving it out would report fewer trials than ran, without a word."""
    from launch.cli import execute_run
    from launch.config import RunConfig
    from launch.experiments import ExperimentError, is_completed
    from world_sim.morphology import load_morphology

    trial = tmp_path / "morphology" / "type1-spsa" / "seed0"
    config = RunConfig(robot="type1", duration_s=5.0)
    execute_run(config, load_morphology("type1"), trial, show_progress=False)
    if damage == "no config.json":
        (trial / "config.json").unlink()
    elif damage == "a config.json of no settings":
        (trial / "config.json").write_text('{"run": {}, "versions": {}}')
    elif damage == "a rewards.csv cut on a line boundary":  # it would count as a shorter run
        rows = (trial / "rewards.csv").read_text().splitlines(keepends=True)
        (trial / "rewards.csv").write_text("".join(rows[:-1]))
    else:
        with open(trial / "rewards.csv", "a") as rewards:
            rewards.write("garbage,row\n")
    with pytest.raises(ExperimentError) as refused:
        collect(tmp_path, ("morphology",), Scale())
    # Its advice must work: a sweep runs a trial that is gone or damaged (experiments.damage)
    # again, but skips one it finds completed (experiments.damage does not read every value).
    run_again = damage in ("a row that is no row", "a rewards.csv cut on a line boundary")
    assert is_completed(trial) != run_again
    if run_again:
        rows = 3 if damage == "a row that is no row" else 1
        assert str(refused.value) == (f"{trial} was damaged since it completed (rewards.csv holds {rows} whole rows, "
                                      "where its summary.json counts 2 windows); a sweep into the directory runs it again")
    else:
        assert str(refused.value).startswith(f"{trial} cannot be read")
        assert str(refused.value).endswith("; remove it (a sweep into the directory then runs it again)")


def test_trials_found_that_did_not_complete_or_ran_other_settings_are_listed_and_not_counted(tmp_path):
    """Counted, they would change the report's numbers without a word: the condition's folder
    of seed 3 holds a run of another gain (hand-edited, or of an older version's defaults)."""
    import dataclasses
    import json
    import shutil

    from launch.cli import execute_run
    from launch.experiments import plan
    from world_sim.morphology import load_morphology

    scale = Scale.for_defaults(0.0025)  # Type 1: 5 s
    planned = {trial.rel_dir: trial.config for trial in plan("morphology", range(5), scale, "inproc")}
    condition = tmp_path / "morphology" / "type1-spsa"
    for seed in range(5):
        config = planned[f"morphology/type1-spsa/seed{seed}"]
        if seed == 3:
            config = dataclasses.replace(config, spsa=dataclasses.replace(config.spsa, gain_a=0.05))
        execute_run(config, load_morphology("type1"), condition / f"seed{seed}", show_progress=False)
    summary = json.loads((condition / "seed1" / "summary.json").read_text())
    (condition / "seed1" / "summary.json").write_text(json.dumps(summary | {"status": "interrupted"}))
    (condition / "seed2" / "summary.json").unlink()
    recorded = json.loads((condition / "seed4" / "config.json").read_text())
    del recorded["run"]["world"]["physics"]["bounce_speed_m_s"]  # as a run of a version before ODE's bounce
    (condition / "seed4" / "config.json").write_text(json.dumps(recorded))
    shutil.copytree(condition / "seed0", condition / "seed00")  # a copy by hand, named as no trial is
    conditions = collect(tmp_path, ("morphology",), scale)
    assert [run.rel_dir for run in conditions["morphology", "type1-spsa"].runs] == ["morphology/type1-spsa/seed0"]
    report = render_report(tmp_path, conditions, scale, ("morphology",))
    assert "### Trials not counted\n" in report
    assert ("- `morphology/type1-spsa/seed00`: not a trial of the sweep's plan (its folders are seed0, seed1, ... "
            "of the seeds the experiment runs).\n"
            "- `morphology/type1-spsa/seed1`: status interrupted.\n"
            "- `morphology/type1-spsa/seed2`: no summary.json (still running, or killed).\n"
            "- `morphology/type1-spsa/seed3`: run with other settings than the sweep's (spsa differ).\n"
            "- `morphology/type1-spsa/seed4`: run with other settings than the sweep's (world differ; its config.json, "
            "of an older version, lacks world.physics.bounce_speed_m_s).\n") in report
    assert "Trials not counted" not in render_report(tmp_path, {}, scale, ())


def test_the_paired_test_pairs_by_seed_over_the_seeds_both_conditions_have():
    from scipy import stats

    from launch.run_stats import paired_p

    a = {0: 1.0, 1: 2.0, 2: 3.5, 3: 9.0, 5: math.nan}
    b = {2: 3.0, 0: 0.5, 1: 1.9, 4: 7.0, 5: 1.0}  # seed 3 and 4 have no partner, seed 5 no number
    p, pairs, difference = paired_p(a, b)
    assert (p, pairs) == (stats.ttest_rel([1.0, 2.0, 3.5], [0.5, 1.9, 3.0]).pvalue, 3)
    assert difference == pytest.approx((0.5 + 0.1 + 0.5) / 3)
    p, pairs, difference = paired_p({0: 1.0}, {0: 2.0})
    assert math.isnan(p) and (pairs, difference) == (1, -1.0)


def test_a_significant_difference_the_other_way_than_the_papers_is_a_disagreement():
    """Random search significantly faster than SPSA, or the flat-terrain gaits significantly
    slower on rough terrain than its own gaits: both P are below 0.05, as the paper's are (or,
    for the terrain, as its reasoning expects), but the difference runs the other way."""
    spsa = Condition("morphology", "type1-spsa", rows=[{"online_cm_s": v, "gait": "trot"} for v in (5.0, 5.5, 6.0)])
    random = Condition("morphology", "type1-random", rows=[
        {"max_cm_s": v, "max_upright_cm_s": v, "gait": "trot"} for v in (15.0, 16.0, 14.0)])
    own, flat = (Condition("terrain", name, rows=[{"reeval_cm_s": v, "snr": 5.0} for v in values])
                 for name, values in ((reeval_condition(0.15, 0.15), (15.0, 16.0, 15.5)),
                                                (reeval_condition(0.0, 0.15), (5.0, 5.5, 6.0))))
    conditions = {("morphology", "type1-spsa"): spsa, ("morphology", "type1-random"): random,
                  ("terrain", own.name): own, ("terrain", flat.name): flat}
    rows = {row.quantity: row for row in paper_rows(conditions, Scale(1.0, 5.0))}
    for quantity in ("Type 1 P, SPSA online vs random search maximum",
                     "Type 1 P, SPSA online vs random search maximum without a fall (not in the paper)",
                     "a = 0.15 m: P, flat-terrain gaits vs own gaits (not tested in the paper)"):
        assert rows[quantity].verdict() == "differs: significant the other way", quantity
    spsa.rows = [{"online_cm_s": v, "gait": "trot"} for v in (25.0, 26.0, 27.0)]
    rows = {row.quantity: row for row in paper_rows(conditions, Scale(1.0, 5.0))}
    assert rows["Type 1 P, SPSA online vs random search maximum"].verdict() == "agrees (significant)"


def test_a_report_plans_only_the_experiments_it_reports():
    """At --duration-scale 300 the terrain runs fit in MAX_TICKS but Type 2's 8000 s do not:
    planning every experiment made the report of a terrain sweep end in a traceback."""
    from pathlib import Path

    conditions = collect(Path("/nonexistent"), ("terrain",), Scale(300.0, 5.0))
    assert {experiment for experiment, _ in conditions} == {"terrain"}


def test_a_report_plans_only_the_seeds_it_finds(tmp_path, monkeypatch):
    """It planned every seed up to the highest folder's: a stray seed999999 made it plan some
    ten million trials."""
    import launch.experiments as ex

    condition = tmp_path / "morphology" / "type1-spsa"
    for seed in (7, 999999):
        (condition / f"seed{seed}").mkdir(parents=True)
    planned_seeds = []
    real_plan = ex.plan

    def plan(name, seeds, scale, engine):
        planned_seeds.append(list(seeds))  # before the plan: the old code's range would take minutes
        return real_plan(name, seeds, scale, engine)

    monkeypatch.setattr(ex, "plan", plan)
    conditions = collect(tmp_path, ("morphology",), Scale())
    assert planned_seeds == [[7, 999999]]
    assert [rel for rel, _ in conditions["morphology", "type1-spsa"].uncounted] == [
        "morphology/type1-spsa/seed7", "morphology/type1-spsa/seed999999"]


def test_a_gait_is_classed_on_the_robot_the_run_recorded_not_on_its_file_as_it_is_now(tmp_path):
    """The legs' places came from the file: one changed since (or another version's layout)
    gave the same θ another class."""
    import json

    from world_sim.morphology import load_morphology

    recorded = json.dumps(load_morphology("type1").to_dict(), sort_keys=True)
    changed = json.loads(recorded)
    for connection in changed["connections"]:  # left and right trade places
        connection["connectors"] = [{"left.a.end": "right.a.end", "right.a.end": "left.a.end"}.get(c, c)
                                    for c in connection["connectors"]]
    robot = tmp_path / "mine.json"
    robot.write_text(json.dumps(changed))
    theta = {m: np.full(9, 0.5) for m in ("spine", "front", "hind", "left", "right")}
    for module in ("hind", "right"):
        theta[module][1] = 0.0
    assert gait_of(str(robot), theta, document_json=recorded) == gait_of("type1", theta)
    assert gait_of(str(robot), theta, document_json=recorded)[0] != gait_of(str(robot), theta)[0]
    from launch.report import _gait_columns
    from launch.run_stats import Run

    run = Run("morphology/mine-spsa/seed0", {"robot": str(robot), "failures": []}, np.zeros(0), np.zeros(0), theta,
              morphology_json=recorded)
    assert _gait_columns(run)["gait"] == gait_of("type1", theta)[0]
    unreadable = json.dumps(json.loads(recorded) | {"extra": 1})  # a document this version refuses
    assert gait_of("type1", theta, document_json=unreadable) == gait_of("type1", theta), "the file, as before"


def test_a_re_evaluation_whose_source_failed_is_listed_with_why(tmp_path):
    """It has no folder: the report showed a smaller n and no word of it (only the sweep's
    stderr, at the time, said why). Trials of seeds an experiment was not run for are not
    listed (a terrain sweep of 3 trials into the folder of a morphology sweep of 10)."""
    import launch.experiments as ex

    source = tmp_path / "morphology" / "type1-random" / "seed0"
    source.mkdir(parents=True)  # it started, and did not complete
    (tmp_path / "morphology" / "type1-spsa" / "seed5").mkdir(parents=True)
    conditions = collect(tmp_path, ("morphology", "terrain"), Scale())
    reeval = ex.random_reeval_condition("type1")
    assert conditions["morphology", reeval].uncounted == [
        (f"morphology/{reeval}/seed0", "not run, as its source morphology/type1-random/seed0 did not complete")]
    assert [rel for rel, _ in conditions["morphology", "type1-random"].uncounted] == ["morphology/type1-random/seed0"]
    assert [rel for rel, _ in conditions["morphology", "type1-spsa"].uncounted] == ["morphology/type1-spsa/seed5"]
    assert not [c.uncounted for (experiment, _), c in conditions.items() if experiment == "terrain" and
                any(not rel.startswith("morphology/type1-spsa/") for rel, _ in c.uncounted)]
    report = render_report(tmp_path, conditions, Scale(), ("morphology", "terrain"))
    assert report.count("`morphology/type1-spsa/seed5`") == 1, "once, though flat terrain's condition shares it"


@pytest.mark.parametrize("sources, says", [
    (["morphology/type1-spsa/seed0"] * 2, "Each failure trial continues the Type 1 SPSA trial of its seed from its saved"),
    ([None, None], "Each failure trial ran from the start (none found a saved state"),
    (["morphology/type1-spsa/seed0", None], "1 of the 2 failure trials continue the Type 1 SPSA trial of their seed"),
])
def test_the_definitions_say_how_the_failure_trials_reached_their_failure(sources, says):
    """A failure trial whose source saved no state (the zenoh engine's, or a state.pkl gone) runs
    from the start: the report said every one continued a saved state."""
    from launch.report import _branch_text

    runs = [Run(f"failure/spine-adapt/seed{i}", {"robot": "type1"}, np.array([2.5]), np.array([0.1]), {},
                branch_of=source) for i, source in enumerate(sources)]
    assert says in _branch_text({("failure", "spine-adapt"): Condition("failure", "spine-adapt", runs=runs)})


def test_a_report_without_failure_trials_says_nothing_of_how_they_ran():
    """A morphology sweep's, or a zenoh sweep's before its failure trials ended: none continued
    a saved state, and none ran from the start either."""
    from launch.report import _branch_text

    assert _branch_text({("failure", "spine-adapt"): Condition("failure", "spine-adapt")}) == ""
