"""A run directory: config.json, rewards.csv, theta.csv, events.jsonl, summary.json.

Rows are written to disk as they happen, each iteration's whole or (on a write error such as
a full disk) not at all, so a crash or Ctrl-C leaves every file complete and valid for what
ran; summary.json is written at the end in any case.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import math
import os
import platform
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from bus.runtime import check_writable, make_directory, stop_signals_handled, write_json_atomic
from module_agent.cpg import N_MOTORS
from module_agent.learners import learner_package

REWARD_COLUMNS = ("window", "t_end_s", "reward_m_s", "kind")
THETA_COLUMNS = ("iteration", "t_s", "module") + tuple(
    f"{name}_m{m + 1}" for m in range(N_MOTORS) for name in ("amplitude", "phase", "offset")
)
ONLINE_ITERATIONS = 100
"""summary.json's online velocity is the mean reward over this many final iterations."""
SWEEP_MANIFEST = "experiment.json"
"""The file that makes a directory a sweep's (launch.experiments.write_manifest), not a run's."""
POSTURE_EVENTS = ("turned_over", "righted")
STALE_ON_START = ("summary.json", "state.pkl", "learning.png")
"""A run's files that only its end writes: removed when a run starts in the folder, so that a
run killed before its end (SIGKILL) leaves none of an earlier run's beside its own rows."""
MODULE_FAULT_EVENTS = ("module_lost", "module_unresponsive")
"""The world's events for a module process that died or hung (its joints locked meanwhile)."""
FALL_SPILL_S = 1.0
"""A fall is recorded when it is nearly over (the root's up axis passes -0.9), so one that
scored in a window may be recorded up to about this long (s) after the window's end."""


def windows_with_posture_change(t_end_s, measured_s: float, posture_change_s) -> np.ndarray:
    """Per window (end times t_end_s, s): whether the robot turned over or righted itself in
    its measured part (the last measured_s seconds: a fall during the settle before it is not
    measured), or within FALL_SPILL_S after its end. Such a window scores the fall, not a gait."""
    t_end_s = np.asarray(t_end_s, dtype=float)
    changes = np.sort(np.asarray(posture_change_s, dtype=float))
    after_start = np.searchsorted(changes, t_end_s - measured_s, side="right")
    until_spill = np.searchsorted(changes, t_end_s + FALL_SPILL_S, side="right")
    return until_spill > after_start


def best_upright_reward(rewards, t_end_s, measured_s: float, posture_change_s) -> float:
    """The best of the rewards (of the windows ending at t_end_s) whose window does not score
    a fall (see windows_with_posture_change); nan if every window does, or there is none."""
    rewards = np.asarray(rewards, dtype=float)
    upright = rewards[~windows_with_posture_change(t_end_s, measured_s, posture_change_s)]
    return float(upright.max()) if upright.size else math.nan


def whole_iteration_rows(windows, windows_per_iteration: int) -> np.ndarray:
    """Indices of the rows, of windows recorded in order and each once, that make whole
    iterations: iteration i is windows i·n to i·n + n − 1 (n = windows_per_iteration), whole
    when all n are recorded. A window that is missing (the one a restarted broadcaster was
    measuring) leaves its iteration out, rather than pair the windows around it."""
    windows = np.asarray(windows, dtype=np.int64)
    if windows.size == 0:
        return np.zeros(0, dtype=np.int64)
    iteration = windows // windows_per_iteration
    return np.flatnonzero(np.bincount(iteration)[iteration] == windows_per_iteration)


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for dist in ("roombots-gait", "mujoco", "eclipse-zenoh", "numpy", "numba", "msgpack"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return versions


def theta_damage(run_dir: Path, summary: dict) -> str | None:
    """What became of a run's theta.csv since its summary.json was written, if anything: gone,
    cut mid-row, or of another number of rows than the summary's theta_rows (for a run before
    they were counted: no rows, where the summary counts iterations)."""
    try:
        theta = (run_dir / "theta.csv").read_bytes()
    except OSError as err:
        return f"{err.filename} cannot be read: {err.strerror or err}"
    if not theta.endswith(b"\n"):
        return "theta.csv ends mid-row"
    rows, counted, iterations = theta.count(b"\n") - 1, summary.get("theta_rows"), summary.get("iterations")
    if isinstance(counted, int) and rows != counted:
        return f"theta.csv holds {rows} whole rows, where its summary.json counts {counted}"
    if counted is None and rows == 0 and isinstance(iterations, int) and iterations > 0:
        return f"theta.csv holds no rows, where its summary.json counts {iterations} iterations"
    return None


def make_out_dir(out_dir: Path) -> None:
    """Make the directory an --out option names; ValueError, naming --out, if it cannot be one
    or cannot take files."""
    make_directory(out_dir, "--out")
    check_writable(out_dir, "--out")


@dataclass(frozen=True)
class Gait:
    """The learners' estimates θ (scaled) per module after an iteration of a run."""
    iteration: int
    t_s: float
    theta: dict[str, tuple[float, ...]]


def read_gait(run_dir: Path, at_s: float | None = None) -> Gait:
    """From run_dir's theta.csv: θ per module after the last iteration ending at or before at_s
    (None: the last one); iteration 0 with no θ (the run's initial θ) when none ended by then.
    A module without a row of that iteration (the zenoh engine writes none for a module that
    died or hung) keeps its latest θ before it. OSError, ValueError, KeyError or TypeError for
    a file that cannot be read."""
    by_iteration: dict[int, tuple[float, dict]] = {}
    with open(run_dir / "theta.csv", newline="") as f:
        for row in csv.DictReader(f):
            t = float(row["t_s"])
            if at_s is not None and t > at_s + 1e-9:
                continue
            entry = by_iteration.setdefault(int(row["iteration"]), (t, {}))
            entry[1][row["module"]] = tuple(float(v) for k, v in row.items() if k not in ("iteration", "t_s", "module"))
    if not by_iteration:
        return Gait(0, 0.0, {})
    theta: dict[str, tuple[float, ...]] = {}
    for iteration in sorted(by_iteration):
        theta.update(by_iteration[iteration][1])
    last = max(by_iteration)
    return Gait(last, by_iteration[last][0], theta)


class OutDirBusy(RuntimeError):
    """Another run is writing the directory a run was to write."""


def hold_directory(path: Path) -> int | None:
    """A lock (flock) on the directory ``path``: its file descriptor, which holds the lock until
    it is closed, or None if another process holds it. The lock goes with its process."""
    directory = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(directory, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(directory)
        return None
    return directory


def run_in_progress(run_dir: Path) -> bool:
    """Whether a run is still writing run_dir: its recorder holds the directory (hold_directory)
    until it closes."""
    held = hold_directory(run_dir)
    if held is None:
        return True
    os.close(held)
    return False


@contextlib.contextmanager
def signals_deferred():
    """Within, a Ctrl-C or SIGTERM waits for the block's end and then takes its course: a row
    and the recorder's count of it are written together or not at all (a signal handler may
    otherwise raise between any two steps). Outside the main thread nothing changes."""
    caught: list[int] = []
    try:
        with stop_signals_handled(lambda signum, _frame: caught.append(signum)):
            yield
    finally:
        if caught:
            signal.raise_signal(caught[0])  # to the handler of before, now that the block is whole


class LineFile:
    """A file of whole lines, appended with one unbuffered write each: a write that fails
    part-way (a full disk) is cut off again, so the file always ends with a complete line."""

    def __init__(self, path: Path, header: str = ""):
        self.path = path
        self.header = header
        """The first line(s), written now: kept by a replace that fails."""
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._size = 0
        if header:
            self.append(header)

    def append(self, text: str) -> None:
        data = text.encode()
        unwritten = memoryview(data)
        try:
            while unwritten:
                unwritten = unwritten[os.write(self._fd, unwritten):]
        except OSError as err:
            os.ftruncate(self._fd, self._size)
            raise OSError(err.errno, err.strerror, str(self.path)) from None  # os.write's names no file
        self._size += len(data)

    def replace(self, text: str) -> None:
        """The file's text replaced by ``text`` (which begins with the header); a write that
        fails leaves the header, in the room the old text made, so that the file stays valid."""
        os.ftruncate(self._fd, 0)
        self._size = 0
        try:
            self.append(text)
        except OSError:
            with contextlib.suppress(OSError):
                self.append(self.header)
            raise

    def close(self) -> None:
        os.close(self._fd)


def csv_lines(rows) -> str:
    """Rows as CSV text, one line each."""
    text = io.StringIO()
    csv.writer(text, lineterminator="\n").writerows(rows)
    return text.getvalue()


class RunRecorder:
    """Writes one run's output files into ``out_dir`` as the run proceeds. config: what
    config.json holds besides the versions, the learner's package (that of its run.learner) and
    the command; measured_s: the measured part of each reward window (s; RewardConfig.measured_s)."""

    def __init__(self, out_dir: Path, config: dict, windows_per_iteration: int, measured_s: float):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        # Held before the first file is written: two runs that passed the CLI's check of the
        # out dir at the same time, or benches into the same folders, would mix their rows.
        self._running = hold_directory(self.out_dir)
        if self._running is None:
            raise OutDirBusy(f"another run is writing {self.out_dir}; wait for it to end or choose another --out")
        self.windows_per_iteration = windows_per_iteration
        self.measured_s = measured_s
        for name in STALE_ON_START:  # a sweep runs a trial again in its folder: no old end beside the new rows
            (self.out_dir / name).unlink(missing_ok=True)
        write_json_atomic(
            self.out_dir / "config.json",
            {**config, "versions": package_versions(),
             "learner_package": learner_package(config.get("run", {}).get("learner")), "command": sys.argv,
             "started_unix_s": time.time()},
        )
        # The headers go to disk now: a run that stops, or is saved, before its first row
        # must leave valid files.
        self._rewards_file = LineFile(self.out_dir / "rewards.csv", csv_lines([REWARD_COLUMNS]))
        self._theta_file = LineFile(self.out_dir / "theta.csv", csv_lines([THETA_COLUMNS]))
        self._events_file = LineFile(self.out_dir / "events.jsonl")
        self.windows: list[int] = []
        self.rewards: list[float] = []
        self.reward_end_s: list[float] = []
        self.kinds: list[str] = []
        self.theta_rows = 0
        """Rows written to theta.csv, the continued run's too (summary.json's theta_rows)."""
        self.started = time.perf_counter()
        self.sim_time_s = 0.0
        self.sim_time_at_start_s = 0.0  # robot time of the run this one continues: not in the real-time factor
        self.last_event_t_s = 0.0
        """Robot time (s) of the latest event recorded."""
        self.first_reward_at: tuple[float, float] | None = None
        """Wall clock (perf_counter) and robot time (s) of the first reward this recorder took."""
        self.extra_summary: dict = {}
        self.ticks_ended: float | None = None
        """Wall clock (perf_counter) when the engine reported its ticks' timing (ticks_timed)."""
        self.event_counts: Counter[str] = Counter()
        """How often each event (events.jsonl's "event") was recorded, the continued run's too."""
        self.posture_change_s: list[float] = []
        self.closed = False

    def restore_files(self, files: dict[str, str]) -> None:
        """Start from another run's rewards.csv, theta.csv and events.jsonl (whole texts, with
        headers): the rows of the run this one continues. A stop meanwhile comes once every file
        and count holds them: the summary of a run stopped half-way through counted none."""
        with signals_deferred():
            for handle in (self._rewards_file, self._theta_file, self._events_file):
                handle.replace(files[handle.path.name])
            rows = list(csv.DictReader(io.StringIO(files["rewards.csv"])))
            self.windows = [int(r["window"]) for r in rows]
            self.rewards = [float(r["reward_m_s"]) for r in rows]
            self.reward_end_s = [float(r["t_end_s"]) for r in rows]
            self.kinds = [r["kind"] for r in rows]
            self.theta_rows = files["theta.csv"].count("\n") - 1
            self.sim_time_s = float(rows[-1]["t_end_s"]) if rows else 0.0
            self.sim_time_at_start_s = self.sim_time_s
            events = [json.loads(line) for line in files["events.jsonl"].splitlines() if line.strip()]
            self.event_counts = Counter(e["event"] for e in events)
            self.last_event_t_s = max((e["t_s"] for e in events), default=0.0)
            self.posture_change_s = [e["t_s"] for e in events if e["event"] in POSTURE_EVENTS]

    def reward(self, window: int, t_end_s: float, reward_m_s: float, kind: str) -> None:
        with signals_deferred():  # the row and its count in the summary, or neither
            self._rewards_file.append(csv_lines([(window, repr(float(t_end_s)), repr(float(reward_m_s)), kind)]))
            self.windows.append(int(window))
            self.rewards.append(float(reward_m_s))
            self.reward_end_s.append(float(t_end_s))
            self.kinds.append(kind)
            self.sim_time_s = t_end_s
            if self.first_reward_at is None:
                self.first_reward_at = (time.perf_counter(), float(t_end_s))

    def theta(self, iteration: int, t_s: float, thetas: dict[str, np.ndarray]) -> None:
        """The learners' estimates θ (scaled) after an iteration, one row per module."""
        with signals_deferred():  # a stop between two parts of a partial write would tear a row
            self._theta_file.append(csv_lines(
                (iteration, repr(float(t_s)), module_id, *(repr(float(v)) for v in thetas[module_id]))
                for module_id in sorted(thetas)))
            self.theta_rows += len(thetas)

    def event(self, t_s: float, event: str, /, **fields) -> None:
        t_s = round(t_s, 9)  # a tick's time, tick × control period, carries float noise: 21.740000000000002
        with signals_deferred():
            self._events_file.append(json.dumps({"t_s": t_s, "event": event, **fields}, sort_keys=True) + "\n")
            self.event_counts[event] += 1
            self.last_event_t_s = max(self.last_event_t_s, t_s)
            if event in POSTURE_EVENTS:
                self.posture_change_s.append(t_s)

    def ticks_timed(self, timing: dict) -> None:
        """The engine's timing of its ticks (world.tick_timing), reported once they have ended."""
        self.extra_summary.update(timing)
        self.ticks_ended = time.perf_counter()

    @property
    def heard_until_s(self) -> float:
        """The latest robot time (s) of a reward or event recorded: the time of an event of the
        launcher's own (a process restarted), which comes after all of those in events.jsonl."""
        return max(self.sim_time_s, self.last_event_t_s)

    @property
    def iterations(self) -> int:
        """Whole iterations recorded (see whole_iteration_rows)."""
        return len(whole_iteration_rows(self.windows, self.windows_per_iteration)) // self.windows_per_iteration

    @property
    def live_realtime_factor(self) -> float | None:
        """Robot time over wall time of the run going on, for its progress display: from the
        first reward this recorder took on, start-up left out as in summary.json's
        realtime_factor; None until a later one has come."""
        if self.first_reward_at is None or self.sim_time_s <= self.first_reward_at[1]:
            return None
        wall_s, robot_s = self.first_reward_at
        elapsed_s = time.perf_counter() - wall_s
        return (self.sim_time_s - robot_s) / elapsed_s if elapsed_s > 0 else math.nan

    def _robot_time_over(self, wall_s: float) -> float:
        return (self.sim_time_s - self.sim_time_at_start_s) / wall_s if wall_s > 0 else math.nan

    def summary(self) -> dict:
        """The run's figures. realtime_factor: robot time over the wall time of the ticks, from
        tick 0 on, once the engine has reported it (``ticking_wall_s``, see ticks_timed); then
        startup_s is the wall time before tick 0 (processes, model, Numba's kernels) and
        shutdown_s the time after the ticks ended (the processes' final reports and exits).
        Before that (a run stopped early) the factor counts from the recorder's start.
        best_upright_velocity_cm_s: the best window in which the robot neither turned over nor
        righted itself (see windows_with_posture_change)."""
        rewards = np.array(self.rewards)
        upright = best_upright_reward(rewards, self.reward_end_s, self.measured_s, self.posture_change_s)
        whole = whole_iteration_rows(self.windows, self.windows_per_iteration)  # a lone last window is no iteration
        online = rewards[whole[-ONLINE_ITERATIONS * self.windows_per_iteration:]]
        wall_s = time.perf_counter() - self.started
        ticking_s = self.extra_summary.get("ticking_wall_s")
        timing = {"wall_time_s": wall_s, "realtime_factor": self._robot_time_over(ticking_s or wall_s)}
        if ticking_s and self.ticks_ended is not None:
            ticks_ended_s = self.ticks_ended - self.started
            timing["startup_s"] = max(0.0, ticks_ended_s - ticking_s)
            timing["shutdown_s"] = max(0.0, wall_s - ticks_ended_s)
        return {
            "online_velocity_cm_s": float(online.mean() * 100) if online.size else None,
            "best_velocity_cm_s": float(rewards.max() * 100) if rewards.size else None,
            "best_upright_velocity_cm_s": None if math.isnan(upright) else upright * 100,
            "duration_s": self.sim_time_s,
            "windows": int(rewards.size),
            "iterations": self.iterations,
            "theta_rows": self.theta_rows,
            "times_turned_over": self.event_counts["turned_over"],
            "module_faults": sum(self.event_counts[e] for e in MODULE_FAULT_EVENTS),
            **timing,
        }

    def close(self, keep_directory_held: bool = False, **extra) -> dict:
        """Write summary.json (with any extra fields) and close the files; idempotent (a
        later call writes nothing and returns a summary computed afresh). The
        directory is released too, unless keep_directory_held: then release_directory does,
        once files written after the summary (learning.png) are in place."""
        try:
            summary = {**self.summary(), **self.extra_summary, **extra}
            if not self.closed:
                write_json_atomic(self.out_dir / "summary.json", summary)
        finally:  # also when the summary cannot be made or written: the files and the lock go
            if not self.closed:
                self.closed = True
                for f in (self._rewards_file, self._theta_file, self._events_file):
                    f.close()
                if not keep_directory_held:
                    self.release_directory()
        return summary

    def release_directory(self) -> None:
        """Let another run have the directory (hold_directory); idempotent."""
        if self._running is not None:
            os.close(self._running)
            self._running = None
