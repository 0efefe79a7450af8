"""The experiments' figures in the style of the paper's Fig. 3: mean velocity against time
with standard-deviation bands, Max (best-so-far) curves, the failure time marked."""

from __future__ import annotations

import contextlib
import json
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus.runtime import written_then_renamed
from launch import experiments as ex
from launch.run_stats import (Condition, Run, best_so_far, mean_std, moving_average, per_iteration, read_events,
                              read_rewards)

SMOOTHING_ITERATIONS = 10
"""Figures show the trailing moving average of the velocity per iteration over this many iterations."""


def _curves(runs: list[Run], which: str, smoothing: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(time s, mean cm/s, std cm/s) across runs of the smoothed velocity ("online") or the
    best-so-far ("max") per iteration, up to the end of the shortest run. Runs are matched by
    their iterations' end times: a run missing an iteration (a window lost in a zenoh run) is
    left out of that point's mean, not shifted against the others."""
    if not runs:
        return None
    series = [best_so_far(r) if which == "max" else per_iteration(r) for r in runs]
    if any(len(v) == 0 for _, v in series):
        return None
    end_s = min(t[-1] for t, _ in series)
    t = np.unique(np.round(np.concatenate([t for t, _ in series]), 9))
    t = t[t <= end_s + 1e-9]
    values = np.full((len(series), len(t)), np.nan)
    for row, (run_t, v) in zip(values, series):
        smoothed = v if which == "max" else moving_average(v, smoothing)
        keep = run_t <= end_s + 1e-9
        row[np.searchsorted(t, np.round(run_t[keep], 9))] = smoothed[keep] * 100
    counted = np.sum(~np.isnan(values), axis=0)
    mean = np.nansum(values, axis=0) / counted
    spread = np.nansum((values - mean) ** 2, axis=0)
    std = np.sqrt(np.divide(spread, counted - 1, out=np.zeros_like(spread), where=counted > 1))
    return t, mean, std


def _plot(ax, curve, label: str, color: str, dashed: bool = False) -> None:
    if curve is None:
        return
    t, mean, std = curve
    ax.plot(t, mean, color=color, linestyle="--" if dashed else "-", label=label, linewidth=1.4)
    ax.fill_between(t, mean - std, mean + std, color=color, alpha=0.15 if dashed else 0.25, linewidth=0)


def _finish(ax, title: str, ylabel: str = "velocity (cm/s), mean ± s.d. over trials") -> None:
    ax.set_title(title)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def _figure(ncols: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=(6 * ncols, 4.2), squeeze=False)
    return plt, fig, axes[0]


def _save(plt, fig, path: Path) -> None:
    """Write the figure beside ``path`` and rename it: one that cannot be written whole (a full
    disk) leaves no torn file, and an earlier figure of that name as it was."""
    fig.tight_layout()
    try:
        with written_then_renamed(path) as partial:
            fig.savefig(partial, dpi=120)
    finally:
        plt.close(fig)


def _caption_n(conditions: list[Condition]) -> str:
    counts = sorted({len(c.runs) for c in conditions})
    return "n = " + "/".join(str(c) for c in counts)


def plot_morphology(path: Path, conditions, scale: ex.Scale) -> None:
    smoothing = scale.iterations(SMOOTHING_ITERATIONS)
    plt, fig, axes = _figure(2)
    for ax, (robot, title) in zip(axes, (("type1", "(a) Type 1"), ("type2", "(b) Type 2"))):
        group = [conditions.get(("morphology", f"{robot}-{learner}"), Condition("", "")) for learner in ex.LEARNERS]
        spsa, rand = group
        _plot(ax, _curves(spsa.runs, "online", smoothing), "SPSA", "tab:blue")
        _plot(ax, _curves(spsa.runs, "max", smoothing), "SPSA Max", "tab:blue", dashed=True)
        _plot(ax, _curves(rand.runs, "online", smoothing), "Random search", "tab:red")
        _plot(ax, _curves(rand.runs, "max", smoothing), "Random search Max", "tab:red", dashed=True)
        _finish(ax, f"{title}, {_caption_n(group)} trials")
    _save(plt, fig, path)


def plot_failure(path: Path, conditions, scale: ex.Scale) -> None:
    smoothing = scale.iterations(SMOOTHING_ITERATIONS)
    at = scale.seconds(ex.FAILURE_AT_S)
    plt, fig, axes = _figure(2)
    for ax, (kind, title) in zip(axes, (("leg", "leg module (left) fails"), ("back", "(c) back module (spine) fails"))):
        group = [conditions.get(("failure", ex.failure_condition(kind, adapt)), Condition("", "")) for adapt in (True, False)]
        _plot(ax, _curves(group[0].runs, "online", smoothing), "adaptation", "tab:blue")
        _plot(ax, _curves(group[1].runs, "online", smoothing), "no adaptation", "tab:orange")
        ax.axvline(at, color="k", linestyle=":", linewidth=1.2, label=f"failure at {at:g} s")
        _finish(ax, f"{title}, {_caption_n(group)} trials")
    _save(plt, fig, path)


REEVALUATION_BAR_WIDTH = 0.38
"""The width of a bar of terrain.png's right panel, whose terrains stand 1 apart."""


@dataclass(frozen=True)
class ReevaluationBar:
    """One bar of terrain.png's right panel: a condition's re-evaluated velocity (cm/s)."""

    x: float
    mean_cm_s: float
    std_cm_s: float
    snr: float
    trials: int
    label: str
    color: str


def reevaluation_bars(conditions) -> list[ReevaluationBar]:
    """The bars of the re-evaluations found: at each terrain (x = its index) its own gait and,
    on a rough terrain, the flat-terrain gait beside it; a terrain with one bar has it centred."""
    bars = []
    for i, a in enumerate(ex.TERRAINS_M):
        kinds = [(a, "own gait", "tab:gray")] + ([(0.0, "flat-terrain gait", "tab:olive")] if a != 0.0 else [])
        found = [(c, label, color) for learned_on, label, color in kinds
                 if (c := conditions.get(("terrain", ex.reeval_condition(learned_on, a)))) is not None and c.rows]
        for k, (c, label, color) in enumerate(found):
            mean, std, n = mean_std(c.values("reeval_cm_s"))
            x = i + (k - (len(found) - 1) / 2) * REEVALUATION_BAR_WIDTH
            bars.append(ReevaluationBar(x, mean, 0.0 if math.isnan(std) else std, mean_std(c.values("snr"))[0], n,
                                        label, color))
    return bars


def plot_terrain(path: Path, conditions, scale: ex.Scale) -> None:
    smoothing = scale.iterations(SMOOTHING_ITERATIONS)
    plt, fig, axes = _figure(2)
    colors = dict(zip(ex.TERRAINS_M, ("tab:blue", "tab:green", "tab:brown")))
    group = [conditions.get(("terrain", ex.amplitude_label(a)), Condition("", "")) for a in ex.TERRAINS_M]
    for a, c in zip(ex.TERRAINS_M, group):
        _plot(axes[0], _curves(c.runs, "online", smoothing), f"a = {a:g} m", colors[a])
    _finish(axes[0], f"(d) SPSA in three terrains, {_caption_n(group)} trials")
    ax = axes[1]
    labelled: set[str] = set()  # each kind of bar named once, by whichever terrain has it first
    bars = reevaluation_bars(conditions)
    for bar in bars:
        ax.bar(bar.x, bar.mean_cm_s, REEVALUATION_BAR_WIDTH, yerr=bar.std_cm_s, color=bar.color, capsize=3,
               label=None if bar.label in labelled else bar.label)
        labelled.add(bar.label)
        # Above the error bar, which would strike a label inside a short bar through.
        ax.text(bar.x, bar.mean_cm_s + bar.std_cm_s, f"SNR\n{bar.snr:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(ex.TERRAINS_M)), [f"a = {a:g} m" for a in ex.TERRAINS_M])
    ax.set_ylabel("re-evaluated velocity (cm/s), mean ± s.d.")
    ax.set_ylim(top=ax.get_ylim()[1] * 1.12)  # room for the labels over the highest bar
    trials = "/".join(str(n) for n in sorted({bar.trials for bar in bars}))
    ax.set_title("final gaits re-evaluated without adaptation" + (f", n = {trials} trials" if bars else ""))
    ax.grid(alpha=0.3, axis="y")
    if labelled:
        ax.legend(fontsize=8)
    _save(plt, fig, path)


RUN_PLOT = "learning.png"
MODULE_EVENTS = {"module_failed": ("fails", "tab:red"), "module_attached": ("attached", "tab:green"),
                 "module_detached": ("detached", "tab:purple"), "module_lost": ("process lost", "tab:orange"),
                 "module_unresponsive": ("process hung", "tab:orange"), "module_rejoined": ("rejoined", "tab:olive")}
"""The events learning.png draws as vertical lines: what they say after the module's name, and their colour."""


SHARED_DASH = 3.0
"""Length of each event line's dash (points, per line width) where several lines share a time."""


def event_line_styles(times_s: list[float]) -> list:
    """The line style of each event line at these times: dotted, but where n lines share a time
    each is a dash in turn, one in n, so that the last drawn does not hide the others."""
    sharing = Counter(times_s)
    drawn: Counter[float] = Counter()
    styles = []
    for t_s in times_s:
        turn, n = drawn[t_s], sharing[t_s]
        drawn[t_s] += 1
        styles.append(":" if n == 1 else (turn * SHARED_DASH, (SHARED_DASH, (n - 1) * SHARED_DASH)))
    return styles


class RunFileError(ValueError):
    """A file of a run holds what its learning curve cannot be drawn from; the message names it."""


@contextlib.contextmanager
def _reading(path: Path):
    """Read ``path`` inside this block: what it holds out of shape raises RunFileError naming it."""
    try:
        yield
    except (KeyError, TypeError, ValueError, AttributeError) as err:  # json.JSONDecodeError is a ValueError
        raise RunFileError(f"{path} cannot be read ({type(err).__name__}: {err})") from None


def plot_run(run_dir: Path) -> Path:
    """One run's learning curve, from its files as they are (also of an unfinished run): every
    window's reward, the velocity per iteration smoothed over SMOOTHING_ITERATIONS, the best
    window so far, module failures, module processes lost or hung, and morphosis as vertical
    lines, and falls as markers.
    Writes and returns run_dir / RUN_PLOT."""
    run_dir = Path(run_dir)
    with _reading(run_dir / "config.json"):
        config = json.loads((run_dir / "config.json").read_text())["run"]
        robot = Path(config["robot"]).stem
        title = f"{robot}, {config['learner']}, seed {config['seed']}"
    growing = not (run_dir / "summary.json").exists()  # read after: the files of a run ending meanwhile are whole
    with _reading(run_dir / "rewards.csv"):
        window, t, reward = read_rewards(run_dir, growing)
    run = Run(run_dir.name, config, t, reward, {}, window=window)
    plt, fig, (ax,) = _figure(1)
    # Dots that a few windows' curve shows plainly and a long run's does not bury its lines under.
    ax.plot(t, reward * 100, ".", color="0.5", markersize=float(np.clip(60 / math.sqrt(max(len(t), 1)), 2, 6)),
            label="window")
    t_it, v_it = per_iteration(run)
    ax.plot(t_it, moving_average(v_it, SMOOTHING_ITERATIONS) * 100, color="tab:blue", linewidth=1.4,
            label=f"per iteration, mean of {SMOOTHING_ITERATIONS}")
    ax.plot(t, np.maximum.accumulate(reward) * 100, color="tab:blue", linestyle="--", drawstyle="steps-post",
            linewidth=1.2, label="best window so far")
    with _reading(run_dir / "events.jsonl"):
        events = read_events(run_dir, growing)
        labelled = set()  # one legend entry per module and kind: a module that hangs 300 times would bury the curve
        lined = [event for event in events if event["event"] in MODULE_EVENTS]
        for event, style in zip(lined, event_line_styles([event["t_s"] for event in lined])):
            what, color = MODULE_EVENTS[event["event"]]
            label = f"{event['module']} {what}"
            ax.axvline(event["t_s"], color=color, linestyle=style, linewidth=1.2,
                       label=None if label in labelled else label)
            labelled.add(label)
        falls = [e["t_s"] for e in events if e["event"] == "turned_over"]
    if falls:
        ax.plot(falls, np.zeros(len(falls)), "v", color="k", markersize=6, clip_on=False, label="turned over")
    summary_path = run_dir / "summary.json"
    if summary_path.exists():
        with _reading(summary_path):
            summary = json.loads(summary_path.read_text())
            if not isinstance(summary, dict):
                raise TypeError(f"it holds a {type(summary).__name__}, not an object")
            online = summary.get("online_velocity_cm_s")
            title += f": online {online:.1f} cm/s" if online is not None else ""
            title += f" ({summary['status']})" if summary.get("status") else ""
    _finish(ax, title, ylabel="velocity (cm/s)")
    path = run_dir / RUN_PLOT
    try:
        _save(plt, fig, path)
    except OSError as err:  # it names the temporary file it writes first, or the file it is renamed to
        raise (OSError(err.errno, err.strerror, str(path)) if err.errno is not None  # not the system's: its own words
               else OSError(f"{RUN_PLOT} cannot be written: {err}")) from None
    return path


PLOTS = {"morphology": plot_morphology, "failure": plot_failure, "terrain": plot_terrain}
