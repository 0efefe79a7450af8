"""Completed runs read back from their directories, and the statistics the report and the
figures compute over them. Only files that runs write are read (config.json, rewards.csv,
theta.csv, events.jsonl, summary.json). load_run uses only completed runs; read_rewards and
read_events read any run's files as they are (a run's learning curve is drawn also while it
runs)."""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from launch import experiments as ex
from launch import recorder
from launch.config import WINDOWS_PER_ITERATION
from launch.recorder import POSTURE_EVENTS, whole_iteration_rows, windows_with_posture_change
from reward_broadcaster.core import RewardConfig

CONVERGENCE_FRACTION = 0.9


@dataclass
class Run:
    rel_dir: str
    config: dict
    t_end_s: np.ndarray
    reward_m_s: np.ndarray
    theta: dict[str, np.ndarray]
    posture_change_s: np.ndarray | None = None
    """Simulated times (s) at which the robot turned over or righted itself; None for a run
    recorded before runs recorded them (no ``times_turned_over`` in its summary)."""
    versions: dict[str, str] = field(default_factory=dict)
    """The package versions it ran with (config.json's ``versions``)."""
    window: np.ndarray | None = None
    """Each reward's window number (rewards.csv's ``window``); None: 0, 1, 2, ... in order."""
    morphology_json: str | None = None
    """The robot's morphology document that config.json recorded, as JSON text; None for a run
    recorded before runs recorded it."""
    branch_of: str | None = None
    """The run whose saved state this one continues (config.json's ``branch_of``); None: from the start."""

    @property
    def robot(self) -> str:
        return Path(self.config["robot"]).stem

    def whole_iteration_rows(self) -> np.ndarray:
        """Indices of the windows that make whole iterations (recorder.whole_iteration_rows)."""
        windows = np.arange(len(self.reward_m_s)) if self.window is None else self.window
        return whole_iteration_rows(windows, WINDOWS_PER_ITERATION)

    @property
    def iterations(self) -> int:
        return len(self.whole_iteration_rows()) // WINDOWS_PER_ITERATION


class DamagedRun(ValueError):
    """A completed run whose files were damaged since (experiments.damage): a sweep runs it again."""


def load_run(out_dir: Path, rel_dir: str) -> Run | None:
    """A completed run, or None (missing, unfinished, interrupted or failed); DamagedRun for
    one whose files were damaged since it completed, ValueError (and others) for files that
    are whole but hold what no run writes."""
    path = out_dir / rel_dir
    summary = ex.finished_summary(path)
    if summary is None:
        return None
    damaged = ex.damage(path, summary)
    if damaged:
        raise DamagedRun(damaged)
    recorded = json.loads((path / "config.json").read_text())
    config = recorded["run"]
    window, t, r = read_rewards(path)
    theta = {m: np.array(v) for m, v in ex.final_theta(path).items()}
    turns = None
    if "times_turned_over" in summary:
        turns = np.array([e["t_s"] for e in read_events(path) if e["event"] in POSTURE_EVENTS])
    document = recorded.get("morphology")
    return Run(rel_dir, config, t, r, theta, turns, recorded.get("versions", {}), window,
               json.dumps(document, sort_keys=True) if isinstance(document, dict) else None, recorded.get("branch_of"))


def run_file_text(path: Path, growing: bool) -> str:
    """The text of a file that a run appends to; of a run still ``growing`` up to its last
    newline only: a line being written as it is read (`plot` during a run) is left for the
    next read, not taken as a cut row."""
    text = path.read_text()
    return text[:text.rfind("\n") + 1] if growing else text


def read_rewards(run_dir: Path, growing: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(window number, window end time s, reward m/s) of every window in run_dir's rewards.csv
    (``growing``: see run_file_text)."""
    window, t, r = [], [], []
    for row in csv.DictReader(io.StringIO(run_file_text(run_dir / "rewards.csv", growing), newline="")):
        window.append(int(row["window"]))
        t.append(float(row["t_end_s"]))
        r.append(float(row["reward_m_s"]))
    return np.array(window, dtype=np.int64), np.array(t), np.array(r)


def read_events(run_dir: Path, growing: bool = False) -> list[dict]:
    """The events of run_dir's events.jsonl, in order (``growing``: see run_file_text);
    ValueError naming the file's line of one that is no JSON (json's own message counts the
    lines of that one line only)."""
    events = []
    for number, line in enumerate(run_file_text(run_dir / "events.jsonl", growing).splitlines(), 1):
        if line.strip():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise ValueError(f"events.jsonl line {number}, column {err.colno}: {err.msg}") from None
    return events


def per_iteration(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """(end time s, velocity m/s) per whole iteration: the mean reward of its two windows."""
    rows = run.whole_iteration_rows()
    v = run.reward_m_s[rows].reshape(-1, WINDOWS_PER_ITERATION).mean(axis=1)
    return run.t_end_s[rows[WINDOWS_PER_ITERATION - 1::WINDOWS_PER_ITERATION]], v


def best_so_far(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """(end time s, best window reward so far m/s) at the end of each whole iteration: the
    "Max" curve (the best of every window by then, those of broken iterations too)."""
    ends = run.whole_iteration_rows()[WINDOWS_PER_ITERATION - 1::WINDOWS_PER_ITERATION]
    return run.t_end_s[ends], np.maximum.accumulate(run.reward_m_s)[ends]


def measured_s(run: Run) -> float:
    """The measured part of the run's reward windows (s): the window after its settle."""
    return RewardConfig(**run.config["reward"]).measured_s


def best_window_turned(run: Run) -> bool | None:
    """Whether the robot turned over or righted itself during the window with the best reward
    (such a window scores the fall, not a gait), or within FALL_SPILL_S after it; None if the
    run did not record it."""
    if run.posture_change_s is None:
        return None
    best = int(np.argmax(run.reward_m_s))
    return bool(windows_with_posture_change(run.t_end_s[best:best + 1], measured_s(run), run.posture_change_s)[0])


def best_upright_reward(run: Run) -> float:
    """The best reward (m/s) of a window that does not score a fall (see
    ``windows_with_posture_change``); nan if the run did not record falls or has no such window."""
    if run.posture_change_s is None:
        return math.nan
    return recorder.best_upright_reward(run.reward_m_s, run.t_end_s, measured_s(run), run.posture_change_s)


def interval_mean(run: Run, start_s: float, end_s: float) -> float:
    """Mean reward (m/s) of the windows ending in (start_s, end_s]."""
    eps = 1e-6
    mask = (run.t_end_s > start_s + eps) & (run.t_end_s <= end_s + eps)
    return float(run.reward_m_s[mask].mean()) if mask.any() else math.nan


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Trailing mean over up to n samples (fewer at the start)."""
    x = np.asarray(x, dtype=float)
    c = np.cumsum(np.insert(x, 0, 0.0))
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(0, i - n)
    return (c[i] - c[lo]) / (i - lo)


def convergence_time(t: np.ndarray, v: np.ndarray, window: int, fraction: float = CONVERGENCE_FRACTION) -> float:
    """First time the trailing ``window``-sample moving average (full windows only) reaches
    ``fraction`` of its final value (the mean of the last ``window`` samples); nan if the
    series is shorter than one window."""
    v = np.asarray(v, dtype=float)
    if window < 1 or len(v) < window:
        return math.nan
    ma = np.convolve(v, np.ones(window) / window, mode="valid")
    reached = np.flatnonzero(ma >= fraction * ma[-1])
    return float(np.asarray(t)[reached[0] + window - 1])


def mean_std(values: list[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (ddof 1; nan below 2 values) and count, ignoring nan."""
    x = np.array([v for v in values if not math.isnan(v)], dtype=float)
    if x.size == 0:
        return math.nan, math.nan, 0
    return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else math.nan, int(x.size)


def welch_p(a: list[float], b: list[float]) -> float:
    """Two-sided p-value of Welch's t-test; nan with fewer than 2 values in a group."""
    from scipy import stats

    a = [v for v in a if not math.isnan(v)]
    b = [v for v in b if not math.isnan(v)]
    if len(a) < 2 or len(b) < 2:
        return math.nan
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def paired_p(a: dict[int, float], b: dict[int, float]) -> tuple[float, int, float]:
    """Two-sided p-value of the paired t-test over the seeds both have a number for, the
    number of those pairs, and the mean of their differences a − b; the p is nan with fewer
    than 2 pairs, the mean with none."""
    from scipy import stats

    seeds = sorted(seed for seed in a.keys() & b.keys() if not (math.isnan(a[seed]) or math.isnan(b[seed])))
    difference = mean_std([a[s] - b[s] for s in seeds])[0]
    if len(seeds) < 2:
        return math.nan, len(seeds), difference
    return float(stats.ttest_rel([a[s] for s in seeds], [b[s] for s in seeds]).pvalue), len(seeds), difference


@dataclass
class Condition:
    """Completed trials of one condition and their per-trial numbers."""

    experiment: str
    name: str
    runs: list[Run] = field(default_factory=list)
    rows: list[dict] = field(default_factory=list)
    uncounted: list[tuple[str, str]] = field(default_factory=list)
    """(run directory, why) of the trials found but not counted (not in runs): not completed,
    or run with other settings than the sweep's (report.collect)."""

    def values(self, column: str) -> list[float]:
        return [float(r[column]) for r in self.rows if r.get(column) not in (None, "")]

    def by_seed(self, column: str) -> dict[int, float]:
        """seed -> the column's number, over the trials that have it."""
        return {int(r["seed"]): float(r[column]) for r in self.rows if r.get(column) not in (None, "")}

    def flags(self, column: str) -> list[bool]:
        """A true/false column, over the trials that have it."""
        return [r[column] == "true" for r in self.rows if r.get(column) in ("true", "false")]

    def gaits(self) -> list[str]:
        return [r["gait"] for r in self.rows]
