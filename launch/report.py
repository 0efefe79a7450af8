"""The experiments' report.md, results.csv and figures, computed from their run directories.

Only completed trials are used (see ``launch.run_stats``), so a report can be made at any
time, also of a sweep that is still running or was interrupted.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from bus.runtime import written_then_renamed
from launch import experiments as ex
from launch.config import WINDOWS_PER_ITERATION, settings_missing_from
from launch.figures import PLOTS, SMOOTHING_ITERATIONS
from launch.gaits import gait_of, leg_places
from launch.run_stats import (CONVERGENCE_FRACTION, Condition, DamagedRun, Run, best_so_far, best_upright_reward,
                              best_window_turned, convergence_time, interval_mean, load_run, mean_std, per_iteration,
                              paired_p, welch_p)

CONVERGENCE_MA_ITERATIONS = 100
ONLINE_S = 400.0
"""Online velocity: the mean reward of the last 400 s, the paper's last 100 iterations of 4 s (e.g. 400–500)."""
AFTER_FAILURE_S = 1000.0
"""After a failure: the paper's interval 3000–4000 s, the last 1000 s of the run."""
SIGNIFICANCE = 0.05
VELOCITY_TOLERANCE = 0.10
MIN_TRIALS_TO_COMPARE = 3
"""Fewer trials give no verdict: two values' spread, and a test of two pairs, say next to nothing."""
TIME_TOLERANCE = 0.50

# ----------------------------------------------------------------------------- per-trial numbers

CSV_COLUMNS = (
    "experiment", "condition", "seed", "run_dir", "robot", "learner", "terrain_m", "failed_module", "adapt",
    "learned_on_m", "iterations", "online_cm_s", "max_cm_s", "max_window_turned", "max_upright_cm_s", "before_cm_s",
    "after_cm_s", "reeval_cm_s", "reeval_sd_cm_s", "snr", "convergence_s", "gait", "hip_phase_fl_rad",
    "hip_phase_fr_rad", "hip_phase_hl_rad", "hip_phase_hr_rad",
)


def _base_row(experiment: str, condition: str, run: Run) -> dict:
    seed = run.config["seed"]
    failures = run.config["failures"]
    return {
        "experiment": experiment, "condition": condition, "seed": seed, "run_dir": run.rel_dir,
        "robot": run.robot, "learner": run.config["learner"],
        "terrain_m": run.config["world"]["terrain"]["amplitude_m"],
        "failed_module": failures[0]["module"] if failures else "",
        "adapt": "" if not failures else str(not run.config["freeze_on_fail"]).lower(),
        "iterations": run.iterations,
    }


def _gait_columns(run: Run) -> dict:
    gait, relative = gait_of(run.config["robot"], run.theta, frozenset(f["module"] for f in run.config["failures"]),
                             run.morphology_json)
    return {"gait": gait, **{f"hip_phase_{p.lower()}_rad": round(v, 4) for p, v in relative.items()}}


def _max_columns(run: Run) -> dict:
    """The best window's reward, whether it scored a fall, and the best that did not."""
    return {
        "max_cm_s": 100 * float(run.reward_m_s.max()),
        "max_window_turned": {True: "true", False: "false", None: ""}[best_window_turned(run)],
        "max_upright_cm_s": 100 * best_upright_reward(run),
    }


def _learning_row(experiment: str, condition: str, run: Run, scale: ex.Scale, duration_s: float) -> dict:
    t, v = per_iteration(run)
    _, best = best_so_far(run)
    curve = best if run.config["learner"] == "random" else v
    window = scale.iterations(CONVERGENCE_MA_ITERATIONS)
    return {
        **_base_row(experiment, condition, run),
        "online_cm_s": 100 * interval_mean(run, duration_s - scale.seconds(ONLINE_S), duration_s),
        **_max_columns(run),
        "convergence_s": convergence_time(t, curve, window),
        **_gait_columns(run),
    }


def _failure_row(condition: str, run: Run, scale: ex.Scale) -> dict:
    at, end = scale.seconds(ex.FAILURE_AT_S), ex.failure_run_s(scale)
    t, v = per_iteration(run)
    after = t > at + 1e-6
    window = scale.iterations(CONVERGENCE_MA_ITERATIONS)
    return {
        **_base_row("failure", condition, run),
        **_max_columns(run),
        "before_cm_s": 100 * interval_mean(run, at - scale.seconds(ONLINE_S), at),
        "after_cm_s": 100 * interval_mean(run, end - scale.seconds(AFTER_FAILURE_S), end),
        # Without adaptation nothing learns after the failure: no convergence to time.
        "convergence_s": None if run.config.get("freeze_on_fail") else convergence_time(t[after] - at, v[after], window),
        **_gait_columns(run),
    }


def _reeval_row(experiment: str, condition: str, run: Run, learned_on: float, scale: ex.Scale) -> dict:
    warmup = scale.reeval_warmup_s()
    counted = run.reward_m_s[run.t_end_s > warmup + 1e-6]
    mean = float(counted.mean()) if counted.size else math.nan
    sd = float(counted.std(ddof=1)) if counted.size > 1 else math.nan
    return {
        **_base_row(experiment, condition, run),
        "learned_on_m": learned_on,
        "reeval_cm_s": 100 * mean,
        "reeval_sd_cm_s": 100 * sd,
        "snr": mean / sd if sd > 0 else math.nan,
        **_gait_columns(run),
    }


def collect(out_dir: Path, experiments: tuple[str, ...], scale: ex.Scale) -> dict[tuple[str, str], Condition]:
    """Every condition of the named experiments with its completed trials (any seed in DIR),
    and the trials it cannot count: not completed, or run with other settings than the sweep
    at this scale would give them (the engine aside; a re-evaluation's initial θ is its
    source's final θ)."""
    conditions: dict[tuple[str, str], Condition] = {}
    seeds_of: dict[str, set[int]] = {}
    """Per experiment, the seeds it has a folder of."""
    for folder in out_dir.glob("*/*/seed*"):
        if folder.name[4:].isdigit():
            seeds_of.setdefault(folder.parent.parent.name, set()).add(int(folder.name[4:]))
    found = sorted(set().union(*seeds_of.values()))
    planned = {trial.rel_dir: trial for experiment in experiments
               for trial in ex.plan(experiment, found, scale, "inproc")}

    final_theta: dict[str, dict[str, tuple[float, ...]]] = {}
    """Of each run loaded so far (a re-evaluation's source comes before it): its final θ."""

    def unlike_the_plan(rel_dir: str, run) -> str | None:
        """Why the run is not the trial the sweep would run there, if it is not."""
        trial = planned[rel_dir]
        if trial.source is not None and not ex.is_completed(out_dir / trial.source):
            return f"its source {trial.source} is not complete, so its initial θ cannot be checked"
        differing = ex.resolve(trial, out_dir, final_theta).config.differences(run.config, frozenset({"engine"}))
        if not differing:
            return None
        # A setting added since may have changed what runs, so a run without it is not counted.
        lacking = [name for name in settings_missing_from(run.config) if name.split(".")[0] in differing]
        older = f"; its config.json, of an older version, lacks {', '.join(lacking)}" if lacking else ""
        return f"run with other settings than the sweep's ({', '.join(differing)} differ{older})"

    def seeds(rel: str) -> list[str]:
        folder = out_dir / rel
        if not folder.is_dir():
            return []
        found = [p.name for p in folder.iterdir() if p.name.startswith("seed") and p.name[4:].isdigit()]
        return [f"{rel}/{name}" for name in sorted(found, key=lambda s: int(s[4:]))]

    def add(experiment: str, name: str, rel: str, make_row) -> None:
        condition = conditions.setdefault((experiment, name), Condition(experiment, name))
        for rel_dir in seeds(rel):
            if rel_dir not in planned:  # made by hand: seed01, or a seed this condition has no trial of
                condition.uncounted.append((rel_dir, "not a trial of the sweep's plan (its folders are seed0, "
                                                     "seed1, ... of the seeds the experiment runs)"))
                continue
            try:
                run = load_run(out_dir, rel_dir)
                row = None if run is None else make_row(run)  # reads the config's settings too
            except DamagedRun as err:
                raise ex.ExperimentError(f"{out_dir / rel_dir} was damaged since it completed ({err}); a sweep "
                                         "into the directory runs it again") from None
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:  # edited by hand, say
                # A sweep runs again only a trial it finds missing, unfinished or damaged
                # (experiments.damage checks the files a run is cut in, not every value of every file).
                raise ex.ExperimentError(f"{out_dir / rel_dir} cannot be read ({type(err).__name__}: {err}); remove "
                                         "it (a sweep into the directory then runs it again)") from None
            if run is not None:
                final_theta[rel_dir] = {m: tuple(theta.tolist()) for m, theta in run.theta.items()}
            if run is None:
                condition.uncounted.append((rel_dir, ex.unfinished_status(out_dir / rel_dir)))
            elif unlike := unlike_the_plan(rel_dir, run):
                condition.uncounted.append((rel_dir, unlike))
            else:
                condition.runs.append(run)
                condition.rows.append(row)
        for rel_dir, trial in planned.items():  # a re-evaluation that never started: its source failed
            if (rel_dir.rsplit("/", 1)[0] == rel and not (out_dir / rel_dir).is_dir() and trial.source is not None
                    and trial.seed in seeds_of.get(trial.experiment, ()) and (out_dir / trial.source).is_dir()
                    and not ex.is_completed(out_dir / trial.source)):
                condition.uncounted.append((rel_dir, f"not run, as its source {trial.source} did not complete"))

    if "morphology" in experiments:
        for robot, duration_s in ex.MORPHOLOGY_S.items():
            for learner in ex.LEARNERS:
                name = f"{robot}-{learner}"
                add("morphology", name, f"morphology/{name}",
                    lambda run, name=name, d=scale.seconds(duration_s): _learning_row("morphology", name, run, scale, d))
            name = ex.random_reeval_condition(robot)
            add("morphology", name, f"morphology/{name}",
                lambda run, name=name: _reeval_row("morphology", name, run, 0.0, scale))
    if "failure" in experiments:
        for kind in ex.FAILED_MODULES:
            for adapt in (True, False):
                name = ex.failure_condition(kind, adapt)
                add("failure", name, f"failure/{name}", lambda run, name=name: _failure_row(name, run, scale))
    if "terrain" in experiments:
        for a in ex.TERRAINS_M:
            source = ex.terrain_learning_trial(a, 0, scale, "inproc")
            rel = source.rel_dir.rsplit("/", 1)[0]
            name = ex.amplitude_label(a)
            d = scale.seconds(ex.MORPHOLOGY_S["type1"] if a == 0.0 else ex.TERRAIN_RUN_S)
            add("terrain", name, rel, lambda run, name=name, d=d: _learning_row("terrain", name, run, scale, d))
        for learned_on, evaluated_on in ex.REEVALUATIONS:
            name = ex.reeval_condition(learned_on, evaluated_on)
            add("terrain", name, f"terrain/{name}",
                lambda run, name=name, a=learned_on: _reeval_row("terrain", name, run, a, scale))
    return conditions


def write_results_csv(path: Path, conditions: dict[tuple[str, str], Condition]) -> None:
    with written_then_renamed(path) as partial, open(partial, "w", newline="") as f:
        writer = csv.DictWriter(f, CSV_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for condition in conditions.values():
            for row in condition.rows:
                writer.writerow({k: _csv_value(row.get(k, "")) for k in CSV_COLUMNS})


def _csv_value(value):
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return value


# ----------------------------------------------------------------------------- the table


@dataclass
class Row:
    """One number the paper's text reports, next to ours. kind: velocity (cm/s), snr, time (s),
    p (a t-test of two groups; ``values`` holds its p and the mean difference of the first group
    over the second, the one that the paper finds, or its reasoning expects, the faster), gait
    (``values`` holds class names) or share (``values`` holds one bool per trial)."""

    section: str
    quantity: str
    paper: float | None
    paper_text: str
    kind: str
    values: list
    n: int | None = None

    def ours(self) -> str:
        if self.kind == "p":
            return "n/a" if math.isnan(self.values[0]) else f"{self.values[0]:.3g}"
        if self.kind == "gait":
            return f"{sum(g == 'trot' for g in self.values)}/{len(self.values)} trot" if self.values else "n/a"
        if self.kind == "share":
            return f"{sum(self.values)}/{len(self.values)}" if self.values else "n/a"
        mean, std, n = mean_std(self.values)
        digits = 0 if self.kind == "time" else 2
        if n == 0:
            return "n/a"
        return f"{mean:.{digits}f}" if n == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"

    def count(self) -> str:
        if self.n is not None:
            return str(self.n)
        if self.kind in ("gait", "share"):
            return str(len(self.values))
        return str(mean_std(self.values)[2])

    def verdict(self) -> str:
        if self.kind == "p":
            p, difference = self.values
            if math.isnan(p):
                return "n/a"
            if self.n is not None and self.n < MIN_TRIALS_TO_COMPARE:
                return "too few trials"
            ours = p < SIGNIFICANCE
            if ours and difference < 0:
                return "differs: significant the other way"
            if self.paper is None:
                return "—"
            paper = self.paper < SIGNIFICANCE
            if ours == paper:
                return "agrees (significant)" if ours else "agrees (not significant)"
            return "differs: significant here" if ours else "differs: not significant here"
        if self.kind == "gait":
            if not self.values:
                return "n/a"
            return "agrees" if all(g == "trot" for g in self.values) else "differs"
        if self.kind == "share":
            return "n/a" if not self.values else "—"
        mean, std, n = mean_std(self.values)
        if n == 0:
            return "n/a"
        if self.paper is None:
            return "—"
        if n < MIN_TRIALS_TO_COMPARE:
            return "too few trials"
        tolerance = (TIME_TOLERANCE if self.kind == "time" else VELOCITY_TOLERANCE) * abs(self.paper)
        tolerance = max(tolerance, 2 * std / math.sqrt(n))
        if abs(mean - self.paper) <= tolerance:
            return "agrees"
        return "lower" if mean < self.paper else "higher"


def interval_label(scale: ex.Scale, start_s: float, end_s: float, paper: str) -> str:
    """The interval a row's numbers are measured over: the paper's own at the paper's scale,
    else the scaled one, naming the paper's it stands for."""
    measured = f"{start_s:g}–{end_s:g} s"
    return measured if measured == paper else f"{measured}, for the paper's {paper}"


def paper_rows(conditions: dict[tuple[str, str], Condition], scale: ex.Scale) -> list[Row]:
    """The rows of the report's table, labelled with the intervals measured at ``scale``."""
    online_s, after_s = scale.seconds(ONLINE_S), scale.seconds(AFTER_FAILURE_S)
    at, end = scale.seconds(ex.FAILURE_AT_S), ex.failure_run_s(scale)
    type1_s, type2_s = scale.seconds(ex.MORPHOLOGY_S["type1"]), scale.seconds(ex.MORPHOLOGY_S["type2"])

    def cond(experiment: str, name: str) -> Condition:
        return conditions.get((experiment, name), Condition(experiment, name))

    def p_row(section, quantity, paper, paper_text, a: list[float], b: list[float]) -> Row:
        """Welch's test of two groups of separate runs, ``a`` the one expected faster."""
        counted = [sum(not math.isnan(v) for v in group) for group in (a, b)]  # as welch_p counts them
        difference = mean_std(a)[0] - mean_std(b)[0]
        return Row(section, quantity, paper, paper_text, "p", [welch_p(a, b), difference], n=min(counted))

    def paired_p_row(section, quantity, paper, paper_text, a: dict[int, float], b: dict[int, float]) -> Row:
        """The paired t-test of two conditions whose trials of a seed continue one saved run,
        ``a`` the one expected faster."""
        p, pairs, difference = paired_p(a, b)
        return Row(section, quantity, paper, paper_text, "p", [p, difference], n=pairs)

    rows: list[Row] = []
    if any(e == "morphology" for e, _ in conditions):
        for robot, label, section, online, rmax, p, conv in (
            ("type1", "Type 1", "5.1 Fig. 3a", 30.7, 20.4, 4.88e-7, 600.0),
            ("type2", "Type 2", "5.1 Fig. 3b", 27.6, 20.5, 1.64e-6, 1800.0),
        ):
            spsa, rand = cond("morphology", f"{robot}-spsa"), cond("morphology", f"{robot}-random")
            rand_reeval = cond("morphology", ex.random_reeval_condition(robot))
            # Type 2 runs until it has converged, longer than the paper's ≈ 30 min: its rows say how long.
            period = (f"{interval_label(scale, type1_s - online_s, type1_s, '1600–2000 s')}, the paper's iterations 400–500"
                      if robot == "type1" else f"last {online_s:g} s of {type2_s:g} s")
            run_length = "" if robot == "type1" else f" in {type2_s:g} s"
            rows += [
                Row(section, f"{label} SPSA online velocity, {period} (cm/s)", online, f"{online}", "velocity",
                    spsa.values("online_cm_s")),
                Row(section, f"{label} random search maximum velocity{run_length} (cm/s)", rmax, f"{rmax}", "velocity",
                    rand.values("max_cm_s")),
                p_row(section, f"{label} P, SPSA online vs random search maximum", p, f"{p:.3g}",
                      spsa.values("online_cm_s"), rand.values("max_cm_s")),
                Row(section, f"{label} random search maxima scored while the robot turned over (not in the paper)",
                    None, "—", "share", rand.flags("max_window_turned")),
                Row(section, f"{label} random search maximum velocity without a fall (cm/s; not in the paper)", None,
                    "—", "velocity", rand.values("max_upright_cm_s")),
                p_row(section, f"{label} P, SPSA online vs random search maximum without a fall (not in the paper)",
                      None, "—", spsa.values("online_cm_s"), rand.values("max_upright_cm_s")),
                Row(section, f"{label} random search best gait re-evaluated (cm/s; not in the paper)", None, "—",
                    "velocity", rand_reeval.values("reeval_cm_s")),
                p_row(section, f"{label} P, SPSA online vs random search best gait re-evaluated (not in the paper)",
                      None, "—", spsa.values("online_cm_s"), rand_reeval.values("reeval_cm_s")),
                Row(section, f"{label} SPSA convergence time (s)", conv, f"≈ {conv:.0f} (≈ {conv / 60:.0f} min)", "time",
                    spsa.values("convergence_s")),
                Row(section, f"{label} random search convergence time, Max curve (s)", 600.0 if robot == "type1" else None,
                    "≈ 600 (≈ 10 min)" if robot == "type1" else "—", "time", rand.values("convergence_s")),
                Row(section, f"{label} SPSA gaits that are trots", None, "all trot-like", "gait", spsa.gaits()),
                Row(section, f"{label} random search gaits that are trots", None, "all trot variations", "gait",
                    rand.gaits()),
            ]
    if any(e == "failure" for e, _ in conditions):
        before_text = interval_label(scale, at - online_s, at, "1600–2000 s")
        after_text = interval_label(scale, end - after_s, end, "3000–4000 s")
        for kind, label, before, after_adapt, after_frozen, p in (
            ("leg", "Leg (left)", 31.4, 27.6, 27.1, 0.33),
            ("back", "Back (spine)", None, 20.9, 13.2, 0.00063),
        ):
            adapt, frozen = cond("failure", ex.failure_condition(kind, True)), cond("failure", ex.failure_condition(kind, False))
            rows += [
                Row("5.2 Fig. 3c", f"{label} failure: before, {before_text} (cm/s)", before,
                    "—" if before is None else f"{before}", "velocity", adapt.values("before_cm_s")),
                Row("5.2 Fig. 3c", f"{label} failure: after, {after_text}, adaptation (cm/s)", after_adapt,
                    f"{after_adapt}", "velocity", adapt.values("after_cm_s")),
                Row("5.2 Fig. 3c", f"{label} failure: after, {after_text}, no adaptation (cm/s)", after_frozen,
                    f"{after_frozen}", "velocity", frozen.values("after_cm_s")),
                paired_p_row("5.2 Fig. 3c", f"{label} failure: P, adaptation vs no adaptation (paired by seed)", p,
                             f"{p:.3g}", adapt.by_seed("after_cm_s"), frozen.by_seed("after_cm_s")),
            ]
    if any(e == "terrain" for e, _ in conditions):
        own = {0.0: (32.8, 2.59, 23.1), 0.075: (23.2, 3.67, 10.5), 0.15: (15.1, 2.31, 4.00)}
        flat = {0.075: (30.6, 2.51), 0.15: (24.7, 4.36)}
        for a, (v, sigma, _) in own.items():
            c = cond("terrain", ex.reeval_condition(a, a))
            rows.append(Row("5.2 Fig. 3d", f"a = {a:g} m: final gait re-evaluated on its terrain (cm/s)", v,
                            f"{v} ± {sigma}", "velocity", c.values("reeval_cm_s")))
        for a, (v, sigma) in flat.items():
            c = cond("terrain", ex.reeval_condition(0.0, a))
            rows.append(Row("5.2", f"a = {a:g} m: flat-terrain gait re-evaluated (cm/s)", v, f"{v} ± {sigma}",
                            "velocity", c.values("reeval_cm_s")))
        for a, (_, _, snr) in own.items():
            c = cond("terrain", ex.reeval_condition(a, a))
            rows.append(Row("5.2", f"a = {a:g} m: SNR y/σ of the re-evaluated gaits", snr, f"{snr:.3g}", "snr",
                            c.values("snr")))
        for a in flat:
            mine, others = cond("terrain", ex.reeval_condition(a, a)), cond("terrain", ex.reeval_condition(0.0, a))
            rows.append(p_row("5.2", f"a = {a:g} m: P, flat-terrain gaits vs own gaits (not tested in the paper)", None,
                              "— (flat gaits faster)", others.values("reeval_cm_s"), mine.values("reeval_cm_s")))
        for a in ex.TERRAINS_M:
            c = cond("terrain", ex.amplitude_label(a))
            rows.append(Row("5.2", f"a = {a:g} m: SPSA gaits that are trots", None, "all trot-like", "gait", c.gaits()))
    return rows


# ----------------------------------------------------------------------------- report.md


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def _settings_line(conditions) -> str:
    runs = [run for condition in conditions.values() for run in condition.runs]
    engines = ", ".join(sorted({run.config["engine"] for run in runs}))
    spsa = [run for run in runs if run.config["learner"] == "spsa"]
    if not spsa:
        return "no completed SPSA trial yet."
    s, w = spsa[0].config["spsa"], spsa[0].config["reward"]
    c_of: dict[str, float] = {}
    for run in spsa:  # c is set per robot (paper §4)
        c_of.setdefault(run.config["robot"], run.config["spsa"]["perturbation_c"])
    c = ", ".join(f"{value:g} ({robot})" for robot, value in c_of.items())
    return (f"SPSA gain a = {s['gain_a']:g} per (m/s), c = {c}, ε = {s['max_step']:g}; reward window "
            f"T = {w['window_s']:g} s, settle {w['settle_s']:g} s; engine {engines} (the two engines compute the "
            "same bits).")


def versions_line(conditions) -> str:
    """The package versions the trials ran with, for a run's bits depend on them (MuJoCo's
    above all); trials with other versions than the rest are counted apart."""
    sets = Counter(tuple(sorted(run.versions.items())) for c in conditions.values() for run in c.runs if run.versions)
    if not sets:
        return ""

    def text(versions) -> str:
        return ", ".join(f"{name} {version}" for name, version in versions)

    if len(sets) == 1:
        return f"Packages: {text(next(iter(sets)))}."
    return "Packages differ between trials: " + "; ".join(
        f"{text(versions)} ({n} trial{'' if n == 1 else 's'})" for versions, n in sets.most_common()) + "."


def _leg_text(conditions) -> str:
    robots = {run.config["robot"]: run.morphology_json for c in conditions.values() for run in c.runs}
    parts = []
    for robot, document_json in sorted(robots.items()):  # a robot as its last trial recorded it
        places = leg_places(robot, document_json)
        if places:
            parts.append(f"{Path(robot).stem}: " + ", ".join(f"{places[p]} = {p}" for p in ("FL", "FR", "HL", "HR")))
    return ("Here " + "; ".join(parts) + ".") if parts else ""


def _branch_text(conditions) -> str:
    """How the failure trials reached their failure: from their seed's saved state, or run from
    the start (the zenoh engine saves none; a state missing or of another version is not used)."""
    runs = [run for c in conditions.values() if c.experiment == "failure" for run in c.runs]
    if not runs:
        return ""
    branched = sum(run.branch_of is not None for run in runs)
    shared = ("its saved state at the failure time (`branch_of` in its config.json; the same bits as running it "
              "again)")
    if branched == len(runs):
        return (f"Each failure trial continues the Type 1 SPSA trial of its seed from {shared}, so a seed's four "
                "failure conditions share their pre-failure run.")
    if branched == 0:
        return "Each failure trial ran from the start (none found a saved state of its seed's Type 1 SPSA trial)."
    return (f"{branched} of the {len(runs)} failure trials continue the Type 1 SPSA trial of their seed from "
            f"{shared}; the others ran from the start (they found no saved state of it).")


def render_report(out_dir: Path, conditions, scale: ex.Scale, experiments: tuple[str, ...]) -> str:
    rows = paper_rows(conditions, scale)
    lines = [
        "# Experiments of section 5, reproduced",
        "",
        f"Trials per condition: completed runs found under `{out_dir.name}/` (every seed there). "
        f"Duration scale {scale.factor:g} (1 = the paper's protocol); one iteration = {scale.iteration_s:g} s. "
        + ("" if scale.factor == 1 else "The verdicts compare these shortened runs with the paper's full-length "
           "ones: they say what the scale does, not whether the paper is reproduced. ")
        + " ".join(filter(None, (_settings_line(conditions), versions_line(conditions)))),
        "",
        "## The paper's numbers and ours",
        "",
        "Ours: mean ± sample standard deviation over trials. Verdict: *agrees* when our mean is within "
        f"{VELOCITY_TOLERANCE:.0%} of the paper's value (convergence times: {TIME_TOLERANCE:.0%}, the paper's are "
        "approximate) or within two standard errors of our mean; otherwise *lower* or *higher*. "
        "P-values (two-sided; Welch's t-test, but the paired t-test for a failure's two conditions, whose "
        "trials of a seed continue one saved run) agree when both are or both are not below "
        f"{SIGNIFICANCE}; one of ours below it differs, whatever the paper's, when its difference runs the "
        "other way than the paper's (or, where the paper gives no P, than its text expects: SPSA faster "
        "than random search, the flat-terrain gaits faster than the rough terrain's own). "
        "Gait rows agree when every trial is classified as a trot. With fewer than "
        f"{MIN_TRIALS_TO_COMPARE} trials a number or P gets no verdict (*too few trials*).",
        "",
    ]
    lines += _md_table(["§", "quantity", "paper", "ours", "n", "verdict"],
                       [[r.section, r.quantity, r.paper_text, r.ours(), r.count(), r.verdict()] for r in rows])
    disagreements = [r for r in rows if r.verdict() in ("lower", "higher", "differs") or r.verdict().startswith("differs")]
    lines += ["", "### Where we disagree with the paper", ""]
    if disagreements:
        lines += [f"- {r.quantity}: paper {r.paper_text}, ours {r.ours()} ({r.verdict()})." for r in disagreements]
    else:
        lines.append("- nowhere, within the tolerances above (or no trials yet).")
    if undecided := sum(r.verdict() == "too few trials" for r in rows):
        rows_have = "1 row has" if undecided == 1 else f"{undecided} rows have"
        lines.append(f"- {rows_have} too few trials for a verdict (fewer than {MIN_TRIALS_TO_COMPARE}).")
    # dict: once each, though a folder shared by two conditions (flat terrain's Type 1 SPSA) is in both
    uncounted = list(dict.fromkeys((rel_dir, why) for c in conditions.values() for rel_dir, why in c.uncounted))
    if uncounted:
        lines += ["", "### Trials not counted", "",
                  "Found but not completed (a sweep into the directory runs them), not run as their source did not "
                  "complete, or run with other "
                  "settings than the sweep's (it refuses them: remove them to have them run again).", ""]
        lines += [f"- `{rel_dir}`: {why}." for rel_dir, why in uncounted]
    lines += ["", "## Figures", ""]
    for experiment in experiments:
        lines.append(f"![{experiment}]({experiment}.png)")
    lines += ["", "## Convergence time per condition", "",
              f"First time the trailing {scale.iterations(CONVERGENCE_MA_ITERATIONS)}-iteration moving average of the "
              f"velocity per iteration (random search: of the best-so-far Max curve) reaches "
              f"{CONVERGENCE_FRACTION:.0%} of its final value (the mean of the last "
              f"{scale.iterations(CONVERGENCE_MA_ITERATIONS)} iterations), as the end time of that window. A trailing "
              f"window cannot end before iteration {scale.iterations(CONVERGENCE_MA_ITERATIONS)}, so a trial given "
              f"{scale.iterations(CONVERGENCE_MA_ITERATIONS) * scale.iteration_s:g} s had reached that level within "
              "the first window, and a curve that reaches its level at once is timed a window late (the paper's "
              "times are read off its curves). Failure runs: measured from the failure, over the iterations after "
              "it; without adaptation nothing learns after it, so there is no time.", ""]
    conv_rows = []
    for condition in conditions.values():
        values = condition.values("convergence_s")
        if condition.rows and values:
            mean, std, n = mean_std(values)
            conv_rows.append([condition.experiment, condition.name,
                              "n/a" if n == 0 else (f"{mean:.0f}" if n == 1 else f"{mean:.0f} ± {std:.0f}"), n])
    lines += _md_table(["experiment", "condition", "convergence time (s)", "n"], conv_rows)
    lines += ["", "## Gaits", "",
              "Each final gait is classified from the phases of the legs' hip motors (motor 1, outer joint A, which "
              "swings the whole leg: every leg of the shipped robots is attached by its half A's end connector). The learned phase θ_cm = −π + 2π·phase_m1 puts motor 1 at the module's clock phase − θ_cm; "
              "all clocks are coupled in phase, so the legs' hip phases ψ = −θ_cm compare directly. With a tolerance of "
              "π/4: **trot** = the diagonal pairs (FL, HR) and (FR, HL) each in phase and the two pairs in antiphase; "
              "**pace** = the lateral pairs (FL, HL) and (FR, HR); **bound** = the front pair (FL, FR) and the hind "
              "pair (HL, HR); anything else is **other**. A leg's place (FL, FR, HL, HR) is read off its position "
              "around the robot's centre in the zero posture, in the spine's frame (x along the spine, front = +x): "
              "the four legs in counter-clockwise order take the places FR, FL, HL, HR in the rotation with the "
              "smallest angular error. A run whose failed module is a leg has no class (n/a): that leg is locked. "
              + _leg_text(conditions)
              + " These are controller phases, not measured foot motion, and the robot may walk in any direction "
              "of the plane, so pace and bound name the two adjacent-pair gaits in the robot's frame (for a "
              "diamond-shaped robot such as Type 1 they are mirror images of each other).", ""]
    gait_rows = []
    for condition in conditions.values():
        for row in condition.rows:
            if row.get("gait") and row["learner"] != "frozen":
                phases = (["—"] * 3 if row["gait"] == "n/a"  # a leg failed: its locked hip has no phase
                          else [f"{row.get(f'hip_phase_{p}_rad', math.nan):+.2f}" for p in ("fr", "hl", "hr")])
                gait_rows.append([condition.experiment, condition.name, row["seed"], row["gait"], *phases])
    lines += _md_table(["experiment", "condition", "seed", "gait", "ψ_FR − ψ_FL", "ψ_HL − ψ_FL", "ψ_HR − ψ_FL"], gait_rows)
    lines += ["", "## Definitions", "",
              f"- Velocity per iteration: the mean reward of its two {scale.iteration_s / WINDOWS_PER_ITERATION:g} s "
              "windows; figures show its trailing "
              f"{scale.iterations(SMOOTHING_ITERATIONS)}-iteration moving average, mean ± std over trials; Max "
              "curves the best window reward so far, mean ± std over trials.",
              f"- Online velocity: mean reward of the last {scale.seconds(ONLINE_S):g} s of the run (the paper's "
              "last 100 iterations of 4 s; Type 1: its iterations 400–500). Random search maximum: the best window "
              "reward of the run; its best gait re-evaluated (not in the paper): the θ of that window, run frozen "
              "as below. A window's reward also holds the robot's transient from the previous window's gait, and "
              "random search changes the whole gait every window.",
              f"- Failure at {scale.seconds(ex.FAILURE_AT_S):g} s; before = the {scale.seconds(ONLINE_S):g} s before "
              f"it, after = the last {scale.seconds(AFTER_FAILURE_S):g} s (the paper's 3000–4000 s, also used for the "
              "leg failure, for which the paper names no interval). No adaptation: every learner frozen at θ_k from "
              f"the first window after the failure. {_branch_text(conditions)}".rstrip(),
              f"- Re-evaluation: the final θ of every module, learners frozen, in a fresh world; "
              f"{scale.reeval_s():g} s of which the first {scale.reeval_warmup_s():g} s (oscillators and robot "
              "starting from rest) are not counted. Re-evaluated velocity = mean window reward; SNR = that mean "
              "divided by the sample standard deviation of the window rewards; the table gives their means over "
              "trials (the paper's σ is the spread over trials).",
              "- Per-trial numbers: `results.csv`.",
              ""]
    return "\n".join(lines)


def write_report(out_dir: Path, experiments: tuple[str, ...]) -> Path:
    """report.md, results.csv and one PNG per experiment in out_dir, for the named experiments
    and every other experiment run into out_dir before (experiment.json)."""
    out_dir = Path(out_dir)
    scale = ex.read_scale(out_dir)
    recorded = ex.recorded_experiments(out_dir)
    present = tuple(e for e in ex.EXPERIMENTS if e in experiments or e in recorded)
    conditions = collect(out_dir, present, scale)
    for experiment in present:
        PLOTS[experiment](out_dir / f"{experiment}.png", conditions, scale)
    write_results_csv(out_dir / "results.csv", conditions)
    path = out_dir / "report.md"
    text = render_report(out_dir, conditions, scale, present)
    with written_then_renamed(path) as partial:  # a report stopped while it is written keeps the one before
        partial.write_text(text)
    return path
