"""`roombots experiment all` with tiny settings: every trial, figure, table and CSV is made,
the report's numbers are those of the run directories (recomputed here from rewards.csv),
and a second invocation runs nothing."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from launch.experiments import Scale
from launch.recorder import FALL_SPILL_S, POSTURE_EVENTS
from reward_broadcaster.core import RewardConfig
from tests.integration.conftest import dies_with_pytest, sigterm_a_thread_other_than_the_main_one
from tests.integration.test_zenoh_engine import events
from tests.shared import assert_same_run

SCALE = "0.004"  # iterations of 5 s: Type 1 10 s (2), Type 2 30 s (6), failure runs 15 s (3), failure at 10 s
TRIALS = 2
WARMUP_S = Scale.for_defaults(float(SCALE)).reeval_warmup_s()
"""A re-evaluation's uncounted start (s): the protocol's warm-up in whole windows, not scaled."""

CONDITIONS = {
    "morphology": ("type1-spsa", "type1-random", "type2-spsa", "type2-random", "reeval-type1-random",
                   "reeval-type2-random"),
    "failure": ("left-adapt", "left-noadapt", "spine-adapt", "spine-noadapt"),
    "terrain": ("a0.075", "a0.15", "reeval-a0-on-a0", "reeval-a0.075-on-a0.075", "reeval-a0.15-on-a0.15",
                "reeval-a0-on-a0.075", "reeval-a0-on-a0.15"),
}


def rewards(run_dir) -> list[tuple[float, float]]:
    with open(run_dir / "rewards.csv") as f:
        return [(float(r["t_end_s"]), float(r["reward_m_s"])) for r in csv.DictReader(f)]


def cm(values) -> list[float]:
    return [100 * v for v in values]


def fmt(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}"


def table(report: str) -> dict[str, dict[str, str]]:
    rows = {}
    for line in report.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0] not in ("§", "---"):
            rows[cells[1]] = dict(zip(("section", "quantity", "paper", "ours", "n", "verdict"), cells))
    return rows


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments") / "all"
    args = [sys.executable, "-m", "launch", "experiment", "all", "--trials", str(TRIALS), "--jobs", "2",
            "--engine", "inproc", "--duration-scale", SCALE, "--no-progress", "--out", str(out)]
    first = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr
    return out, first, args


@pytest.mark.slow
def test_every_trial_and_output_is_written(sweep):
    out, first, _ = sweep
    assert "34 trials run, 0 already done, 0 failed" in first.stdout
    for experiment, names in CONDITIONS.items():
        for name in names:
            for seed in range(TRIALS):
                summary = json.loads((out / experiment / name / f"seed{seed}" / "summary.json").read_text())
                assert summary["status"] == "completed", (experiment, name, seed)
    for png in ("morphology.png", "failure.png", "terrain.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, png
    report = (out / "report.md").read_text()
    gait_table = [line.split("|")[1:-1] for line in report.split("## Gaits")[1].split("## Definitions")[0].splitlines()
                  if line.startswith("|") and not line.startswith(("| experiment", "|---", "| ---"))]
    packages = re.search(r"Packages: (.*)\.", report).group(1).split(", ")
    assert f"mujoco {metadata.version('mujoco')}" in packages
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    # one row per trial and condition: 4 morphology + 2 of their re-evaluations + 4 failure
    # + 3 terrain learning + 5 re-evaluations
    assert len(rows) == TRIALS * (4 + 2 + 4 + 3 + 5)
    failure_rows = [r for r in rows if r["experiment"] == "failure"]
    assert {r["convergence_s"] == "" for r in failure_rows if r["condition"].endswith("-noadapt")} == {True}, \
        "nothing learns after the failure without adaptation: no convergence time"
    assert {r["convergence_s"] == "" for r in failure_rows if r["condition"].endswith("-adapt")} == {False}
    learned = [r for r in rows if r["learner"] != "frozen"]
    assert {r["gait"] for r in learned if r["failed_module"] != "left"} <= {"trot", "pace", "bound", "other"}
    assert {r["gait"] for r in learned if r["failed_module"] == "left"} == {"n/a"}, "a locked leg does not swing"
    # Every learned gait, a failed leg's n/a too: the table left those out, which its text names.
    classified = sorted((r["condition"], r["seed"], r["gait"]) for r in rows if r["learner"] != "frozen" and r["gait"])
    assert classified and sorted((condition.strip(), seed.strip(), gait.strip())
                                 for _, condition, seed, gait, *_ in gait_table) == classified
    assert {tuple(cell.strip() for cell in phases) for _, _, _, gait, *phases in gait_table if gait.strip() == "n/a"} \
        == {("—", "—", "—")}


@pytest.mark.slow
def test_protocol_durations_are_scaled(sweep):
    out, _, _ = sweep
    assert [t for t, _ in rewards(out / "morphology/type1-spsa/seed0")] == [2.5, 5.0, 7.5, 10.0]
    assert len(rewards(out / "morphology/type2-random/seed1")) == 12  # 8000 s, twice Type 1
    config = json.loads((out / "failure/spine-noadapt/seed1/config.json").read_text())["run"]
    assert config["failures"] == [{"module": "spine", "time_s": 10.0}] and config["freeze_on_fail"]
    assert config["duration_s"] == 15.0 and config["engine"] == "inproc"
    assert [(e["event"], e["module"], e["t_s"]) for e in events(out / "failure/spine-noadapt/seed1")] == [("module_failed", "spine", 10.0)]
    kinds = [r["kind"] for r in csv.DictReader(open(out / "failure/spine-noadapt/seed1/rewards.csv"))]
    assert kinds[:4] == ["plus", "minus"] * 2 and set(kinds[4:]) == {"frozen"}


@pytest.mark.slow
def test_failure_trials_continue_the_type1_learning_trials(sweep):
    out, _, _ = sweep
    learning = out / "morphology/type1-spsa/seed1"
    for condition in CONDITIONS["failure"]:
        trial = out / "failure" / condition / "seed1"
        branch_of = json.loads((trial / "config.json").read_text())["branch_of"]
        assert not Path(branch_of).is_absolute() and (trial / branch_of).resolve() == learning.resolve()
        assert rewards(trial)[:4] == rewards(learning)


@pytest.mark.slow
def test_reevaluations_start_from_the_sources_final_theta(sweep):
    out, _, _ = sweep
    for source, reeval in (("morphology/type1-spsa/seed1", "terrain/reeval-a0-on-a0.15/seed1"),
                           ("terrain/a0.075/seed0", "terrain/reeval-a0.075-on-a0.075/seed0"),
                           ("morphology/type2-random/seed0", "morphology/reeval-type2-random/seed0")):
        with open(out / source / "theta.csv") as f:
            rows = list(csv.DictReader(f))
        last = max(int(r["iteration"]) for r in rows)
        final = {r["module"]: [float(v) for k, v in r.items() if k not in ("iteration", "t_s", "module")]
                 for r in rows if int(r["iteration"]) == last}
        config = json.loads((out / reeval / "config.json").read_text())["run"]
        assert config["learner"] == "frozen" and config["initial_theta"] == final
        assert config["robot"] == json.loads((out / source / "config.json").read_text())["run"]["robot"]
        with open(out / reeval / "theta.csv") as f:  # frozen: the estimate never moves
            for r in csv.DictReader(f):
                assert [float(v) for k, v in r.items() if k not in ("iteration", "t_s", "module")] == final[r["module"]]


@pytest.mark.slow
def test_report_numbers_equal_those_recomputed_from_the_runs(sweep):
    out, _, _ = sweep
    rows = table((out / "report.md").read_text())

    def trials(rel):
        return [rewards(out / rel / f"seed{s}") for s in range(TRIALS)]

    def mean_in(series, lo, hi):
        return float(np.mean([r for t, r in series if lo < t <= hi]))

    def check(quantity, values):
        assert rows[quantity]["ours"] == fmt(values), quantity
        assert rows[quantity]["n"] == str(TRIALS)

    def reevaluated(rel):
        counted = [[r for t, r in s if t > WARMUP_S + 1e-6] for s in trials(rel)]
        assert all(len(c) == 2 for c in counted)  # the warm-up, then two counted windows
        return cm(np.mean(c) for c in counted), [np.mean(c) / np.std(c, ddof=1) for c in counted]

    def reeval(learned, evaluated):
        return reevaluated(f"terrain/reeval-a{learned}-on-a{evaluated}")

    for robot, label, end in (("type1", "Type 1", 10.0), ("type2", "Type 2", 30.0)):
        online = cm(mean_in(s, end - 5.0, end) for s in trials(f"morphology/{robot}-spsa"))
        best = cm(max(r for _, r in s) for s in trials(f"morphology/{robot}-random"))
        period = "5–10 s, for the paper's 1600–2000 s, the paper's iterations 400–500" if robot == "type1" else f"last 5 s of {end:g} s"
        check(f"{label} SPSA online velocity, {period} (cm/s)", online)
        check(f"{label} random search maximum velocity{'' if robot == 'type1' else f' in {end:g} s'} (cm/s)", best)
        p = stats.ttest_ind(online, best, equal_var=False).pvalue
        assert rows[f"{label} P, SPSA online vs random search maximum"]["ours"] == f"{p:.3g}"
        best_gait = reevaluated(f"morphology/reeval-{robot}-random")[0]
        check(f"{label} random search best gait re-evaluated (cm/s; not in the paper)", best_gait)
        p = stats.ttest_ind(online, best_gait, equal_var=False).pvalue
        assert rows[f"{label} P, SPSA online vs random search best gait re-evaluated (not in the paper)"]["ours"] == f"{p:.3g}"

    for module, label in (("left", "Leg (left)"), ("spine", "Back (spine)")):
        adapt, frozen = trials(f"failure/{module}-adapt"), trials(f"failure/{module}-noadapt")
        check(f"{label} failure: before, 5–10 s, for the paper's 1600–2000 s (cm/s)", cm(mean_in(s, 5.0, 10.0) for s in adapt))
        after_adapt = cm(mean_in(s, 10.0, 15.0) for s in adapt)
        after_frozen = cm(mean_in(s, 10.0, 15.0) for s in frozen)
        check(f"{label} failure: after, 10–15 s, for the paper's 3000–4000 s, adaptation (cm/s)", after_adapt)
        check(f"{label} failure: after, 10–15 s, for the paper's 3000–4000 s, no adaptation (cm/s)", after_frozen)
        p = stats.ttest_rel(after_adapt, after_frozen).pvalue  # each seed's two continue one saved run
        assert rows[f"{label} failure: P, adaptation vs no adaptation (paired by seed)"]["ours"] == f"{p:.3g}"

    for a in ("0", "0.075", "0.15"):
        velocity, snr = reeval(a, a)
        check(f"a = {a} m: final gait re-evaluated on its terrain (cm/s)", velocity)
        check(f"a = {a} m: SNR y/σ of the re-evaluated gaits", snr)
    for a in ("0.075", "0.15"):
        check(f"a = {a} m: flat-terrain gait re-evaluated (cm/s)", reeval("0", a)[0])

    with open(out / "results.csv") as f:
        results = {(r["condition"], r["seed"]): r for r in csv.DictReader(f)}
    for seed, series in enumerate(trials("morphology/type2-random")):
        row = results[("type2-random", str(seed))]
        assert math.isclose(float(row["max_cm_s"]), 100 * max(r for _, r in series), rel_tol=1e-12)
        assert math.isclose(float(row["online_cm_s"]), 100 * mean_in(series, 25.0, 30.0), rel_tol=1e-12)
        best_end_s = max(series, key=lambda window: window[1])[0]
        turned = [e for e in events(out / row["run_dir"])
                  if e["event"] in POSTURE_EVENTS and best_end_s - RewardConfig.window_s < e["t_s"] <= best_end_s + FALL_SPILL_S]
        assert row["max_window_turned"] == str(bool(turned)).lower()
    assert rows["Type 2 random search maxima scored while the robot turned over (not in the paper)"]["n"] == str(TRIALS)


@pytest.mark.slow
def test_verdicts_say_plainly_where_we_disagree(sweep):
    out, _, _ = sweep
    report = (out / "report.md").read_text()
    assert "The verdicts compare these shortened runs with the paper's full-length ones" in report
    rows = table(report)
    assert rows["Type 1 SPSA online velocity, 5–10 s, for the paper's 1600–2000 s, the paper's iterations 400–500 (cm/s)"]["paper"] == "30.7"
    assert rows["Back (spine) failure: P, adaptation vs no adaptation (paired by seed)"]["paper"] == "0.00063"
    for row in rows.values():
        assert re.fullmatch(r"agrees.*|lower|higher|differs.*|too few trials|n/a|—", row["verdict"]), row
    # Two trials give a number no verdict: 22 ± 18 'agreed' with the paper's 23.1 so.
    assert rows["Type 1 SPSA online velocity, 5–10 s, for the paper's 1600–2000 s, the paper's iterations 400–500 "
                "(cm/s)"]["verdict"] == "too few trials"
    undecided = sum(r["verdict"] == "too few trials" for r in rows.values())
    disagreeing = [r["quantity"] for r in rows.values() if r["verdict"] in ("lower", "higher")
                   or r["verdict"].startswith("differs")]
    section = report.split("### Where we disagree with the paper")[1].split("## Figures")[0]
    for quantity in disagreeing:
        assert quantity in section
    assert f"- {undecided} rows have too few trials for a verdict (fewer than 3)." in section


@pytest.mark.slow
def test_a_second_invocation_skips_every_finished_trial(sweep):
    out, _, args = sweep
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/*/seed*/summary.json")}
    again = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "0 trials run, 34 already done, 0 failed" in again.stdout
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/*/seed*/summary.json")} == before
    without_scale = args[:args.index("--duration-scale")] + args[args.index("--duration-scale") + 2:]
    rebuilt = subprocess.run([*without_scale, "--report-only"], capture_output=True, text=True, timeout=120)
    assert rebuilt.returncode == 0 and "report rebuilt from the trials in" in rebuilt.stdout, rebuilt.stderr
    other_scale = [("0.01" if a == SCALE else a) for a in args]
    refused = subprocess.run([*other_scale, "--report-only"], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "--duration-scale 0.004, not 0.01" in refused.stderr


def test_a_reevaluation_done_from_another_theta_fails_alone(sweep, tmp_path):
    """Whether a finished re-evaluation used its source's final θ is known only once the sweep
    reaches it: it is reported as failed, and the sweep goes on rather than stopping there."""
    out, _, args = sweep
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    stale = copy / "morphology" / "reeval-type1-random" / "seed0" / "config.json"
    config = json.loads(stale.read_text())
    config["run"]["initial_theta"] = {module: [0.5] * 9 for module in config["run"]["initial_theta"]}
    stale.write_text(json.dumps(config))
    again = subprocess.run([*args[:args.index("--out")], "--out", str(copy)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 1, again.stderr
    assert "0 trials run, 33 already done, 1 failed" in again.stdout
    assert "reeval-type1-random/seed0 was run with other settings (initial_theta differ)" in again.stdout + again.stderr
    assert ("- `morphology/reeval-type1-random/seed0`: run with other settings than the sweep's (initial_theta "
            "differ).") in (copy / "report.md").read_text(), "nor does the report count it"


def test_a_trial_whose_files_were_damaged_since_it_completed_is_run_again_to_the_same_bits(sweep, tmp_path):
    """A rewards.csv cut on a line boundary (by a disk, or by hand) would count as a shorter
    run, a re-evaluation's source without its theta.csv ended the sweep in a traceback, and
    one whose theta.csv lost its last row counted its earlier θ as the final one."""
    out, _, args = sweep
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    cut = copy / "morphology" / "type1-spsa" / "seed1" / "rewards.csv"
    lost = copy / "morphology" / "type2-random" / "seed0" / "theta.csv"
    short = copy / "morphology" / "type2-random" / "seed1" / "theta.csv"
    whole = {path: path.read_bytes() for path in (cut, lost, short)}
    for path in (cut, short):
        path.write_bytes(b"".join(whole[path].splitlines(keepends=True)[:-1]))
    lost.unlink()
    again = subprocess.run([*args[:args.index("--out")], "--out", str(copy)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "3 trials run, 31 already done, 0 failed" in again.stdout, again.stdout + again.stderr
    assert {path: path.read_bytes() for path in whole} == whole
    garbled = copy / "morphology" / "type1-random" / "seed1" / "theta.csv"
    garbled.write_text(garbled.read_text().replace(",", ",x", 5))
    refused = subprocess.run([*args[:args.index("--out")], "--out", str(copy)], capture_output=True, text=True,
                             timeout=300)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
    assert f"{garbled} cannot be read (KeyError: 't_s'); remove its run" in refused.stderr  # its header garbled too


def test_a_report_of_a_directory_without_an_experiment_is_refused(tmp_path, capsys):
    from tests.in_process_cli import roombots_here

    code, err = roombots_here(capsys, "experiment", "all", "--report-only", "--trials", "3", "--out", str(tmp_path / "typo"))
    assert code == 2 and "holds no experiment (experiment.json): nothing to report" in err
    assert f"warning: --trials: ignored with --report-only, which reports every trial in {tmp_path / 'typo'}" in err
    assert not (tmp_path / "typo").exists()


def test_both_engines_start_a_trial_from_the_same_initial_theta(tmp_path):
    """Re-evaluations pass θ through RunConfig.initial_theta; the zenoh engine serves it to the
    module processes and gives the same bits as in-process."""
    from launch.cli import execute_run
    from launch.config import RunConfig
    from world_sim.morphology import load_morphology

    theta = {m: tuple(float(v) for v in np.linspace(0.2, 0.8, 9)[::k]) for k, m in
             zip((1, -1, 1, -1, 1), ("spine", "front", "hind", "left", "right"))}
    for engine in ("inproc", "zenoh"):
        config = RunConfig(learner="frozen", duration_s=4.0, engine=engine, initial_theta=theta)
        summary = execute_run(config, load_morphology("type1"), tmp_path / engine, show_progress=False)
        assert summary["status"] == "completed"
    assert_same_run(tmp_path / "inproc", tmp_path / "zenoh")
    with open(tmp_path / "zenoh" / "theta.csv") as f:
        for row in csv.DictReader(f):
            assert tuple(float(v) for k, v in row.items() if k not in ("iteration", "t_s", "module")) == theta[row["module"]]


@contextlib.contextmanager
def a_long_sweep_writing_rewards(out: Path, jobs: int = 1, **streams):
    """A sweep of the morphology experiment's first trials, of 8000 s and more (--duration-scale
    4), ``jobs`` at a time, once as many trials have written rewards: (the sweep's process, the
    first trial's rewards.csv, Type 1 SPSA's). Every process of it is killed at the end, whatever
    happened."""
    sweep = subprocess.Popen([sys.executable, "-m", "launch", "experiment", "morphology", "--trials", "1",
                              "--jobs", str(jobs), "--duration-scale", "4", "--no-progress", "--out", str(out)],
                             start_new_session=True, preexec_fn=dies_with_pytest, **streams)
    try:
        trial_rewards = out / "morphology" / "type1-spsa" / "seed0" / "rewards.csv"
        deadline = time.monotonic() + 120
        while len([r for r in out.glob("morphology/*/seed0/rewards.csv") if len(r.read_text().splitlines()) > 2]) < jobs:
            assert time.monotonic() < deadline and sweep.poll() is None, "the trials wrote no rewards"
            time.sleep(0.2)
        assert len(trial_rewards.read_text().splitlines()) > 2
        yield sweep, trial_rewards
    finally:
        with contextlib.suppress(ProcessLookupError):  # the pool's workers too
            os.killpg(sweep.pid, signal.SIGKILL)
        sweep.wait()


def test_a_sweep_stops_on_a_sigterm_that_lands_in_one_of_its_threads(tmp_path):
    """The kernel hands a process's SIGTERM (or Ctrl-C) to any of its threads: the sweep must stop
    when the pool's thread gets it too, not only once the running trial (here 8000 s) ends."""
    with a_long_sweep_writing_rewards(tmp_path / "long", stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True) as (sweep, trial_rewards):
        sigterm_a_thread_other_than_the_main_one(sweep.pid)  # the pool's
        _, err = sweep.communicate(timeout=30)
    assert sweep.returncode == 130 and "Traceback" not in err, err
    assert json.loads((trial_rewards.parent / "summary.json").read_text())["status"] == "interrupted", err


def state_of(pid: int) -> str | None:
    """A process's state letter (Z: a zombie), or None if there is none of that pid."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def children_of(pid: int) -> list[int]:
    """PIDs of the live processes whose parent is pid."""
    found = []
    for entry in Path("/proc").iterdir():
        with contextlib.suppress(OSError, IndexError):
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split() if entry.name.isdigit() else ["Z"]
            if fields[0] != "Z" and int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def workers_of(sweep_pid: int) -> list[int]:
    """PIDs of a sweep's pool workers (not its resource tracker)."""
    return [pid for pid in children_of(sweep_pid) if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]


def test_the_workers_of_a_sweep_killed_with_sigkill_end_their_trials_and_exit(tmp_path):
    """Nothing can stop them on the sweep's way out: its death must, or they would run on as
    orphans, and a second sweep into the same directory would not be refused."""
    with a_long_sweep_writing_rewards(tmp_path / "killed", stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL) as (sweep, trial_rewards):
        workers = [pid for pid in children_of(sweep.pid) if b"multiprocessing" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert workers
        sweep.kill()
        sweep.wait()
        deadline = time.monotonic() + 30
        while any(state_of(pid) not in (None, "Z") for pid in workers):
            assert time.monotonic() < deadline, "a worker outlived its sweep"
            time.sleep(0.2)
    assert json.loads((trial_rewards.parent / "summary.json").read_text())["status"] == "interrupted"


def test_a_stopped_worker_ends_once_its_trial_is_closed_and_the_sweep_still_stops(tmp_path):
    """A worker stopped by a SIGTERM (timeout's or systemd's, to the whole group) went back to the
    pool's queue ignoring every later SIGTERM, and a sibling's death can leave that queue's lock
    taken: the pool, which then terminates its workers and waits for them, waited for ever."""
    with a_long_sweep_writing_rewards(tmp_path / "sweep", jobs=2, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True) as (sweep, _):
        stopped, _ = workers_of(sweep.pid)
        os.kill(stopped, signal.SIGTERM)
        deadline = time.monotonic() + 60
        while state_of(stopped) not in (None, "Z"):
            assert time.monotonic() < deadline, "the stopped worker went on"
            time.sleep(0.2)
        assert "interrupted" in [json.loads(s.read_text())["status"]
                                 for s in (tmp_path / "sweep").glob("morphology/*/seed0/summary.json")]
        sweep.send_signal(signal.SIGTERM)
        _, err = sweep.communicate(timeout=60)
    assert sweep.returncode == 130, err
    assert "a worker died while morphology/" in err  # the stopped worker's end: its trials run again


@pytest.mark.slow
def test_the_trials_of_a_worker_killed_mid_trial_run_again_to_the_same_bits(sweep, tmp_path):
    """An out-of-memory kill of one worker broke the whole pool: every trial still running or
    queued was reported failed, and their dependants too. They run again in a new pool."""
    out, _, args = sweep
    again = tmp_path / "killed"
    command = [*args[:args.index("all")], "morphology", *args[args.index("all") + 1:args.index("--out")], "--out",
               str(again)]
    sweep_process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True, preexec_fn=dies_with_pytest)
    try:
        deadline = time.monotonic() + 120
        while not any(not (d / "summary.json").exists() for d in again.glob("morphology/*/seed*")):
            assert time.monotonic() < deadline and sweep_process.poll() is None, "no trial started"
            time.sleep(0.01)
        workers = workers_of(sweep_process.pid)
        os.kill(workers[0], signal.SIGKILL)
        stdout, stderr = sweep_process.communicate(timeout=300)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(sweep_process.pid, signal.SIGKILL)
        sweep_process.wait()
    assert sweep_process.returncode == 0, stdout + stderr
    assert "12 trials run, 0 already done, 0 failed" in stdout, stdout + stderr
    assert "a worker died while morphology/" in stderr and "; it runs again" in stderr
    for name in CONDITIONS["morphology"]:
        for seed in range(TRIALS):
            for file in ("rewards.csv", "theta.csv"):
                path = Path("morphology", name, f"seed{seed}", file)
                assert (again / path).read_bytes() == (out / path).read_bytes(), path
