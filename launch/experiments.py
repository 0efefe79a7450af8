"""`roombots experiment`: the paper's section 5 as sweeps of ordinary runs.

Every trial is a run directory ``DIR/<experiment>/<condition>/seed<N>`` written by
``launch.cli.execute_run``, so it can be inspected, rendered and re-run like any other.
A trial whose directory holds a ``summary.json`` with status "completed" is skipped, so an
interrupted sweep continues where it stopped. Trials run in parallel in a process pool.

The protocol (paper §5, 10 trials per condition, seeds 0..N-1):

- morphology: Type 1 for 2000 s (400 iterations) and Type 2 for 8000 s, SPSA and random search
  (Type 2 until it has converged: at 4000 s its SPSA curve is still rising).
- failure: Type 1, SPSA for 4000 s; at 2000 s a leg module (``left``) or the back module
  (``spine``) fails; with adaptation, and with every learner frozen at the failure. With the
  inproc engine each trial continues from the saved end state of the morphology experiment's
  Type 1 SPSA trial of its seed (the same bits as running its first 2000 s again, see
  ``launch.inproc``), so the four failure conditions share their pre-failure runs.
- terrain: Type 1, SPSA for 2000 s on a = 0, 0.075, 0.15 m; then every final gait is
  re-evaluated with its learners frozen on its own terrain, and the flat-terrain gaits on both
  rough terrains. The flat-terrain learning trials are the morphology experiment's Type 1
  SPSA trials (the same runs, run once).

Learning settings are the defaults of `roombots run`; nothing here is tuned.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from bus.runtime import exit_with
from bus.validate import missing_keys
from launch.config import WINDOWS_PER_ITERATION, Failure, Morphosis, RunConfig
from launch.inproc import STATE_FILE, BranchError
from launch.recorder import SWEEP_MANIFEST, theta_damage
from module_agent.cpg import GAIT_BUILD_UP_S, CpgConfig
from module_agent.learners import SpsaConfig
from reward_broadcaster.core import RewardConfig
from world_sim.world import WorldConfig

log = logging.getLogger(__name__)

EXPERIMENTS = ("morphology", "failure", "terrain")
NAMES = (*EXPERIMENTS, "all")

# The paper's protocol, in seconds of robot time (one iteration = two reward windows, 2.5 s each
# by default: 5 s; the paper's 500 iterations in 2000 s had 2 s windows).
MORPHOLOGY_S = {"type1": 2000.0, "type2": 8000.0}
"""Type 2: "as long as it needs to converge" (the paper's took ≈ 30 min; at 4000 s ours was still
rising, from about 4000 s to 8000 s its mean gains 1 cm/s, see README "Our full run"); both
learners get the same time."""
LEARNERS = ("spsa", "random")
FAILURE_AT_S = 2000.0
FAILURE_RUN_S = 4000.0
FAILED_MODULES = {"leg": "left", "back": "spine"}
"""The paper's leg and back module of Type 1."""
TERRAIN_RUN_S = 2000.0
TERRAINS_M = (0.0, 0.075, 0.15)
REEVAL_S = 200.0
"""Length of a re-evaluation that counts, after its warm-up."""
REEVAL_WARMUP_S = GAIT_BUILD_UP_S
"""Re-evaluation time not counted (not scaled). Type 1's learned gaits reach their steady speed
within 20–30 s; counting from 5 s on halved their y/σ (README, "Our full run")."""


class ExperimentError(RuntimeError):
    """A sweep that cannot go on as asked; the message says why and what to do."""


def run_config_from_dict(data: dict) -> RunConfig:
    """The RunConfig that ``RunConfig.to_dict()`` (config.json's "run") describes; settings it
    lacks, whole sections too (a config.json of an older version), take today's defaults."""
    data = _with_defaults(RunConfig().to_dict(), data)
    theta = data.get("initial_theta")
    return RunConfig(**{
        **data,
        "failures": tuple(Failure(**f) for f in data["failures"]),
        "cpg": CpgConfig(**data["cpg"]),
        "spsa": SpsaConfig(**data["spsa"]),
        "world": WorldConfig.from_dict(data["world"]),
        "reward": RewardConfig(**data["reward"]),
        "initial_theta": None if theta is None else {m: tuple(v) for m, v in theta.items()},
        "morphosis": tuple(Morphosis(**change) for change in data.get("morphosis", ())),
    })


def _with_defaults(defaults: dict, found: dict) -> dict:
    """``found`` with what it lacks of ``defaults``, section by section."""
    return {**defaults, **{key: _with_defaults(defaults[key], value)
                           if isinstance(defaults.get(key), dict) and isinstance(value, dict) else value
                           for key, value in found.items()}}


def default_run_args() -> argparse.Namespace:
    """The options of `roombots run` at their defaults (so the sweep uses the code's defaults)."""
    from launch.cli import add_run_arguments

    parser = argparse.ArgumentParser(add_help=False)
    add_run_arguments(parser)
    return parser.parse_args([])


def make_config(engine: str, **options) -> RunConfig:
    """A run's config from `roombots run` options (robot, learner, duration, terrain, fail,
    freeze_on_fail, seed); everything else at the command's defaults."""
    from launch.cli import config_from_args

    args = default_run_args()
    for name, value in options.items():
        if not hasattr(args, name):
            raise AttributeError(f"`roombots run` has no option {name!r}")
        setattr(args, name, value)
    args.engine = engine
    config, _ = config_from_args(args)
    return config


@dataclass(frozen=True)
class Scale:
    """Shrinks the protocol: every duration, failure time and averaging interval is
    multiplied by ``factor`` and rounded to whole iterations (at least one)."""

    factor: float = 1.0
    iteration_s: float = WINDOWS_PER_ITERATION * RewardConfig.window_s

    def seconds(self, protocol_s: float) -> float:
        return max(1, round(protocol_s * self.factor / self.iteration_s)) * self.iteration_s

    def iterations(self, protocol_iterations: int) -> int:
        return max(1, round(protocol_iterations * self.factor))

    @classmethod
    def for_defaults(cls, factor: float) -> Scale:
        args = default_run_args()
        return cls(factor, WINDOWS_PER_ITERATION * args.window)

    @property
    def window_s(self) -> float:
        return self.iteration_s / WINDOWS_PER_ITERATION

    def reeval_warmup_s(self) -> float:
        """Re-evaluation time not counted, in whole windows."""
        return math.ceil(REEVAL_WARMUP_S / self.window_s - 1e-9) * self.window_s

    def reeval_s(self) -> float:
        """Re-evaluation run length: warm-up plus the counted part (at least two windows)."""
        return self.reeval_warmup_s() + max(2, round(REEVAL_S * self.factor / self.window_s)) * self.window_s


def amplitude_label(a: float) -> str:
    return f"a{a:g}"


@dataclass(frozen=True)
class Trial:
    """One run of a sweep. ``source``: the trial whose final θ this one starts from, frozen
    (re-evaluations); its config gets ``initial_theta`` once the source has finished.
    ``branch_of``: the trial whose saved end state this one continues (if it saved one).
    ``save_state``: save the end state for branches."""

    experiment: str
    condition: str
    seed: int
    config: RunConfig
    source: str | None = None
    branch_of: str | None = None
    save_state: bool = False

    @property
    def rel_dir(self) -> str:
        return f"{self.experiment}/{self.condition}/seed{self.seed}"


def morphology_trial(robot: str, learner: str, seed: int, scale: Scale, engine: str) -> Trial:
    """Type 1 SPSA trials save their end state: the failure trials continue from it."""
    config = make_config(engine, robot=robot, learner=learner, duration=scale.seconds(MORPHOLOGY_S[robot]), seed=seed)
    branched = robot == "type1" and learner == "spsa" and engine == "inproc"
    return Trial("morphology", f"{robot}-{learner}", seed, config, save_state=branched)


def reeval_trial(experiment: str, condition: str, source: Trial, scale: Scale, engine: str, terrain: float = 0.0) -> Trial:
    """``source``'s final gait run frozen (its seed, ``terrain``) for the re-evaluation time."""
    config = make_config(engine, robot=source.config.robot, learner="frozen", duration=scale.reeval_s(),
                         terrain=terrain, seed=source.seed)
    return Trial(experiment, condition, source.seed, config, source.rel_dir)


def random_reeval_condition(robot: str) -> str:
    return f"reeval-{robot}-random"


def morphology_trials(seeds: Sequence[int], scale: Scale, engine: str) -> list[Trial]:
    """Both robots with both learners, and random search's best gaits re-evaluated (its
    maximum is one window's reward, which a transient between two random gaits can make)."""
    learning = [morphology_trial(robot, learner, seed, scale, engine)
                for robot in MORPHOLOGY_S for learner in LEARNERS for seed in seeds]
    return learning + [reeval_trial("morphology", random_reeval_condition(robot),
                                    morphology_trial(robot, "random", seed, scale, engine), scale, engine)
                       for robot in MORPHOLOGY_S for seed in seeds]


def failure_condition(kind: str, adapt: bool) -> str:
    return f"{FAILED_MODULES[kind]}-{'adapt' if adapt else 'noadapt'}"


def failure_run_s(scale: Scale) -> float:
    """How long a failure trial runs (s): the protocol's 4000 s scaled, and at least one
    iteration past the failure, which a tiny scale would otherwise put at the very end."""
    return max(scale.seconds(FAILURE_RUN_S), scale.seconds(FAILURE_AT_S) + scale.iteration_s)


def failure_trials(seeds: Sequence[int], scale: Scale, engine: str) -> list[Trial]:
    """The four failure conditions per seed; in process, after the Type 1 SPSA trials that they
    continue from (so `experiment failure` alone runs each seed's first 2000 s once too)."""
    at = scale.seconds(FAILURE_AT_S)
    assert at == scale.seconds(MORPHOLOGY_S["type1"]), "failure branches start where the Type 1 trials end"
    sources = {seed: morphology_trial("type1", "spsa", seed, scale, engine) for seed in seeds} if engine == "inproc" else {}
    return [*sources.values()] + [
        Trial("failure", failure_condition(kind, adapt), seed,
              make_config(engine, duration=failure_run_s(scale), fail=[f"{module}@{at!r}"],
                          freeze_on_fail=not adapt, seed=seed),
              branch_of=sources[seed].rel_dir if sources else None)
        for kind, module in FAILED_MODULES.items() for adapt in (True, False) for seed in seeds
    ]


def terrain_learning_trial(a: float, seed: int, scale: Scale, engine: str) -> Trial:
    if a == 0.0:  # the same runs as the morphology experiment's Type 1 SPSA trials
        return morphology_trial("type1", "spsa", seed, scale, engine)
    return Trial("terrain", amplitude_label(a), seed,
                 make_config(engine, duration=scale.seconds(TERRAIN_RUN_S), terrain=a, seed=seed))


def reeval_condition(learned_on: float, evaluated_on: float) -> str:
    return f"reeval-{amplitude_label(learned_on)}-on-{amplitude_label(evaluated_on)}"


REEVALUATIONS = tuple((a, a) for a in TERRAINS_M) + tuple((0.0, a) for a in TERRAINS_M if a != 0.0)
"""(learned on, evaluated on): every gait on its own terrain, the flat gaits on the rough ones."""


def terrain_trials(seeds: Sequence[int], scale: Scale, engine: str) -> list[Trial]:
    trials = [terrain_learning_trial(a, seed, scale, engine) for a in TERRAINS_M for seed in seeds]
    for learned_on, evaluated_on in REEVALUATIONS:
        for seed in seeds:
            trials.append(reeval_trial("terrain", reeval_condition(learned_on, evaluated_on),
                                       terrain_learning_trial(learned_on, seed, scale, engine), scale, engine, evaluated_on))
    return trials


PLANS = {"morphology": morphology_trials, "failure": failure_trials, "terrain": terrain_trials}


def experiments_of(name: str) -> tuple[str, ...]:
    return EXPERIMENTS if name == "all" else (name,)


def plan(name: str, seeds: Sequence[int], scale: Scale, engine: str) -> list[Trial]:
    """Every trial of experiment ``name`` ("all": of every experiment) for each of seeds, each once."""
    trials: dict[str, Trial] = {}
    for experiment in experiments_of(name):
        for trial in PLANS[experiment](seeds, scale, engine):
            trials.setdefault(trial.rel_dir, trial)
    return list(trials.values())


# ----------------------------------------------------------------------------- run directories


def final_theta(run_dir: Path) -> dict[str, tuple[float, ...]]:
    """The learners' last estimate θ (scaled) per module, from theta.csv (see read_gait)."""
    from launch.recorder import read_gait

    theta = read_gait(run_dir).theta
    if not theta:
        raise ExperimentError(f"{run_dir / 'theta.csv'} holds no estimate")
    return theta


def finished_summary(run_dir: Path) -> dict | None:
    """The run's summary.json if it says the run completed, else None (missing, unfinished,
    interrupted or failed)."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) and summary.get("status") == "completed" else None


def unfinished_status(run_dir: Path) -> str:
    """Why a run that did not complete did not, in a few words: its status, or no summary."""
    try:
        status = json.loads((run_dir / "summary.json").read_text()).get("status")
    except FileNotFoundError:
        return "no summary.json (still running, or killed)"
    except (OSError, ValueError, AttributeError):
        return "a summary.json that cannot be read"
    return f"status {status}"


def damage(run_dir: Path, summary: dict) -> str | None:
    """What became of a completed run's files since (by a disk, or by hand), if anything: a
    rewards.csv that does not hold the summary's windows whole would count as a shorter run,
    and a theta.csv gone, cut or short of rows would give no final θ, or an earlier one."""
    try:
        rewards = (run_dir / "rewards.csv").read_bytes()
    except OSError as err:
        return f"{err.filename} cannot be read: {err.strerror or err}"
    rows = rewards.count(b"\n") - 1
    if not rewards.endswith(b"\n") or rows != summary.get("windows"):
        return f"rewards.csv holds {rows} whole rows, where its summary.json counts {summary.get('windows')} windows"
    return theta_damage(run_dir, summary)


def completed_summary(run_dir: Path) -> dict | None:
    """The run's summary.json if the run completed and its files are as it left them, else
    None: a sweep runs it (again)."""
    summary = finished_summary(run_dir)
    return summary if summary is not None and damage(run_dir, summary) is None else None


def is_completed(run_dir: Path) -> bool:
    return completed_summary(run_dir) is not None


def check_same_settings(run_dir: Path, config: RunConfig) -> None:
    """ExperimentError unless the finished run in run_dir was made with config's settings
    (the engine aside: both give the same bits)."""
    try:
        recorded = json.loads((run_dir / "config.json").read_text())["run"]
        differing = config.differences(recorded, frozenset({"engine"}))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:  # AttributeError: "run": []
        raise ExperimentError(f"{run_dir} has a summary but no readable config.json ({type(err).__name__}: {err}); "
                              "remove it (the sweep then runs it again)") from None
    if differing:
        raise ExperimentError(
            f"{run_dir} was run with other settings ({', '.join(differing)} differ) than this sweep would use; "
            f"remove it or choose another --out"
        )


def resolve(trial: Trial, out_dir: Path, read: Mapping[str, dict[str, tuple[float, ...]]] = {}) -> Trial:
    """The trial with its initial θ filled in from its finished source; ``read``: the final θ
    of sources read already, by their run directory (theta.csv is not read again)."""
    if trial.source is None:
        return trial
    try:
        theta = read[trial.source] if trial.source in read else final_theta(out_dir / trial.source)
    except (OSError, ValueError, KeyError, TypeError) as err:  # damaged since it completed
        raise ExperimentError(f"{out_dir / trial.source / 'theta.csv'} cannot be read ({type(err).__name__}: {err}); "
                              "remove its run (the sweep then runs it again)") from None
    return dataclasses.replace(trial, config=dataclasses.replace(trial.config, initial_theta=theta))


def write_manifest(out_dir: Path, scale: Scale, experiments: tuple[str, ...] = ()) -> None:
    """DIR/experiment.json: the scale of every trial in DIR (a DIR holds one scale only) and
    the experiments run into it so far (the report covers them all)."""
    from launch.recorder import make_out_dir, write_json_atomic

    path = out_dir / SWEEP_MANIFEST
    data = {"duration_scale": scale.factor, "iteration_s": scale.iteration_s, "experiments": [],
            "created_unix_s": time.time(), "command": sys.argv}
    if (out_dir / "config.json").exists():
        raise ExperimentError(f"--out {out_dir} holds a run, not a sweep; give another directory")
    try:
        make_out_dir(out_dir)
    except ValueError as err:
        raise ExperimentError(str(err)) from None
    if path.exists():
        data = read_manifest(out_dir)
        if data.get("duration_scale") != scale.factor:
            raise ExperimentError(
                f"{out_dir} holds trials at --duration-scale {data.get('duration_scale')}, not {scale.factor}; "
                f"give --duration-scale {data.get('duration_scale')} to go on with them, or choose another --out"
            )
    known = set(data.get("experiments", [])) | set(experiments)
    data["experiments"] = [e for e in EXPERIMENTS if e in known]
    write_json_atomic(path, data)


@contextlib.contextmanager
def sweep_lock(out_dir: Path, busy_hint: str = "wait for it to end or choose another --out"):
    """Hold out_dir for this sweep while the body runs (a flock on the directory, which goes
    with the process); ExperimentError (ending in busy_hint) if another sweep holds it: two
    sweeps writing the same trial directories would interleave their rows."""
    from launch.recorder import hold_directory, make_out_dir

    try:
        make_out_dir(out_dir)
    except ValueError as err:
        raise ExperimentError(str(err)) from None
    directory = hold_directory(out_dir)
    if directory is None:
        raise ExperimentError(f"another sweep is writing {out_dir}; {busy_hint}")
    try:
        yield
    finally:
        os.close(directory)


def read_manifest(out_dir: Path) -> dict:
    """DIR/experiment.json; ExperimentError if it is not one that write_manifest wrote."""
    path = out_dir / SWEEP_MANIFEST
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ExperimentError(f"{path} is not valid JSON ({err}); choose another --out") from None
    if missing_keys(data, ("duration_scale", "iteration_s")):
        raise ExperimentError(f"{path} is not an experiment manifest (no duration_scale, iteration_s); "
                              "choose another --out")
    for name in ("duration_scale", "iteration_s"):
        value = data[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise ExperimentError(f"{path} is not an experiment manifest ({name} {json.dumps(value)} is no "
                                  "positive number); choose another --out")
    experiments = data.get("experiments", [])
    if not isinstance(experiments, list) or not set(experiments) <= set(EXPERIMENTS):
        raise ExperimentError(f"{path} is not an experiment manifest (experiments {json.dumps(experiments)} is no "
                              f"list of {', '.join(EXPERIMENTS)}); choose another --out")
    return data


def recorded_experiments(out_dir: Path) -> tuple[str, ...]:
    return tuple(read_manifest(out_dir).get("experiments", ()))


def read_scale(out_dir: Path) -> Scale:
    data = read_manifest(out_dir)
    return Scale(data["duration_scale"], data["iteration_s"])


# ----------------------------------------------------------------------------- the pool

SIGNAL_CHECK_S = 0.5
"""How often the sweep's main thread wakes to run a signal handler whose signal another thread got."""

_job_running = False
_stopping = False
_orphaned = False
"""In a worker: its sweep died (SWEEP_DEATH_SIGNAL), and can read no result."""
SWEEP_DEATH_SIGNAL = signal.SIGHUP
"""The signal a worker asks for when its sweep dies: not SIGTERM, the sweep's own stop."""


def _on_sigterm(signum, _frame):
    global _stopping
    _stopping = True
    if _job_running:
        # A worker can get two: the group's (timeout, systemd, Slurm), then the sweep's terminate.
        # The second must not cut the trial's clean-up short, which writes its summary.json.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise KeyboardInterrupt("SIGTERM")
    sys.exit(0)


def _on_sweep_death(signum, frame):
    global _orphaned
    _orphaned = True
    signal.signal(SWEEP_DEATH_SIGNAL, signal.SIG_IGN)  # sent again as each of the sweep's threads ends
    _on_sigterm(signum, frame)


def _worker_init(sweep_pid: int | None = None) -> None:
    # Ctrl-C reaches the whole process group: the launcher alone handles it and stops the
    # workers with SIGTERM, which ends a running trial through execute_run's finally.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    # A worker draws no progress bar, but tqdm would make a multiprocessing lock for it: a worker
    # that ends with os._exit (see run_trial) leaves it to the resource tracker, which warns of
    # "leaked semaphore objects" once the sweep ends. A thread lock serves one process as well.
    import tqdm

    tqdm.tqdm.set_lock(threading.RLock())
    if sweep_pid is not None:  # a sweep killed with SIGKILL stops no worker: its death does
        signal.signal(SWEEP_DEATH_SIGNAL, _on_sweep_death)
        exit_with(sweep_pid, SWEEP_DEATH_SIGNAL)


def run_trial(config: RunConfig, run_dir: str, branch_from: str | None = None, save_state: bool = False) -> dict:
    """One trial in a worker process; returns its summary (status "interrupted" on SIGTERM,
    after which the worker ends instead of returning it: see below)."""
    global _job_running
    if _stopping:  # stopped between two trials (a SIGTERM while it sent a result back): it runs no more
        os._exit(0)
    _job_running = True
    try:
        from launch.cli import execute_run
        from world_sim.morphology import load_morphology

        morphology = load_morphology(config.robot)
        try:
            return execute_run(config, morphology, Path(run_dir), show_progress=False,
                               branch_from=branch_from, save_state=save_state)
        except BranchError as err:  # e.g. saved by an older version of the code
            log.warning("%s runs from the start: %s", run_dir, err)
            return execute_run(config, morphology, Path(run_dir), show_progress=False, save_state=save_state)
    except KeyboardInterrupt:
        return {"status": "interrupted"}
    finally:
        _job_running = False
        if _orphaned or _stopping:
            # The trial's files are closed. Nobody reads the result (an orphan), or this worker,
            # stopped, must not wait in the pool's queue for a next trial: it ignores SIGTERM
            # now, and a sibling's death can leave the queue's lock taken, so the pool, which
            # then terminates its workers, would wait for it for ever. The sweep takes the
            # worker's end for a death, as one stopping takes it anyway.
            os._exit(0)


@dataclass
class SweepResult:
    completed: list[str]
    skipped: list[str]
    failed: dict[str, str]


WORKER_STOP_S = 120.0
"""Wall seconds a stopped worker's trial may take to close (its processes stopped, its files
written) before the worker is killed."""


def stop_workers(workers: list, stop_s: float = WORKER_STOP_S) -> None:
    """SIGTERM to each worker process until it has ended, SIGKILL after stop_s. The running
    trial closes its files with status "interrupted". One SIGTERM is not enough: a worker whose
    trial is in its clean-up ignores it (stop_signals_ignored), then takes the next trial queued
    or waits in the pool for one, and the sweep waited for it for ever once a stopped sibling's
    exit had broken the pool."""
    deadline = time.monotonic() + stop_s
    while (alive := [w for w in workers if w.is_alive()]) and time.monotonic() < deadline:
        for worker in alive:
            worker.terminate()
        for worker in alive:
            worker.join(SIGNAL_CHECK_S / len(alive))
    for worker in alive:
        log.warning("a worker did not end within %g s of its stop: killed", stop_s)
        worker.kill()
        worker.join()


MAX_WORKER_DEATHS = 2
"""A trial whose worker process died (killed, out of memory) is run again in a new pool, up to
this many deaths in all: its pool's other trials die with it (the pool ends every worker), and
which of them was the cause cannot be told."""


def run_trials(trials: list[Trial], out_dir: Path, jobs: int, show_progress: bool = True) -> SweepResult:
    """Run every trial not yet completed, ``jobs`` at a time; a re-evaluation starts once its
    source has finished. A failing trial is reported and the others go on; the trials of a
    worker that died are run again (MAX_WORKER_DEATHS)."""
    from tqdm import tqdm

    from launch.cli import bar_intervals

    result = SweepResult([], [], {})
    by_dir = {t.rel_dir: t for t in trials}
    finished: set[str] = set()
    waiting: list[Trial] = []
    for trial in trials:
        run_dir = out_dir / trial.rel_dir
        if trial.source is None and is_completed(run_dir):
            check_same_settings(run_dir, trial.config)
            finished.add(trial.rel_dir)
            result.skipped.append(trial.rel_dir)
        else:
            waiting.append(trial)
    for trial in waiting:  # sources outside this plan must already be there
        if trial.source is not None and trial.source not in by_dir and is_completed(out_dir / trial.source):
            finished.add(trial.source)

    bar = tqdm(total=len(trials), initial=len(result.skipped), unit="trial", desc="trials",
               disable=not show_progress, dynamic_ncols=True, **bar_intervals())
    jobs = max(1, jobs)

    def new_pool() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init, initargs=(os.getpid(),))

    pool = new_pool()
    running: dict[Future, Trial] = {}
    """The trials handed to the pool, no more than it has workers: a worker's death then costs
    only the trials it and its siblings were running."""
    deaths: dict[str, int] = {}
    shown_counts = ""

    def show_counts(refresh: bool = True) -> None:
        """The bar's counts, where they changed. Queued: waiting for a worker, or for the trial
        they continue from."""
        nonlocal shown_counts
        counts = f"running {len(running)}, queued {len(waiting)}, failed {len(result.failed)}"
        if counts != shown_counts:
            bar.set_postfix_str(counts, refresh=refresh)
            shown_counts = counts

    def count_done() -> None:
        """One more trial done, drawn at once with the counts it leaves (the trial no longer
        among them): tqdm's update draws only once its interval has passed."""
        show_counts(refresh=False)
        bar.update(1) or bar.refresh()

    def settle(future: Future) -> bool:
        """Record a trial that ended; whether its pool broke (a worker died)."""
        trial = running.pop(future)
        error = future.exception()
        died = isinstance(error, BrokenProcessPool)
        if died:
            deaths[trial.rel_dir] = deaths.get(trial.rel_dir, 0) + 1
            if deaths[trial.rel_dir] < MAX_WORKER_DEATHS:
                log.warning("a worker died while %s ran (killed, out of memory, or stopped by a SIGTERM of its "
                            "own); it runs again", trial.rel_dir)
                waiting.insert(0, by_dir[trial.rel_dir])  # as planned: resolved again when it starts
                return died
            result.failed[trial.rel_dir] = f"its worker died {deaths[trial.rel_dir]} times ({error})"
            log.error("trial %s failed: %s", trial.rel_dir, result.failed[trial.rel_dir])
        elif error is not None:  # one broken trial must not stop the sweep
            log.error("trial %s failed: %s", trial.rel_dir, error)
            result.failed[trial.rel_dir] = f"{type(error).__name__}: {error}"
        elif (status := future.result().get("status")) == "completed":
            finished.add(trial.rel_dir)
            result.completed.append(trial.rel_dir)
        else:
            result.failed[trial.rel_dir] = f"status {status}"
        count_done()
        return died

    def replace_pool(broken: ProcessPoolExecutor) -> ProcessPoolExecutor:
        """A new pool for one whose worker died, once its other workers have closed their
        trials' files (status interrupted): the new one may run them again in the same
        directories. Every future of the broken pool has failed by then."""
        broken.shutdown(wait=True)
        for future in [f for f in running if f.done()]:
            settle(future)
        return new_pool()

    try:
        while waiting or running:
            for trial in list(waiting):
                if len(running) >= jobs:
                    break
                if trial.branch_of is not None and trial.branch_of not in finished and trial.branch_of in by_dir \
                        and trial.branch_of not in result.failed:
                    continue  # its branch point is still being run
                if trial.source is not None and trial.source not in finished:
                    if trial.source in result.failed or (trial.source not in by_dir and not is_completed(out_dir / trial.source)):
                        waiting.remove(trial)
                        result.failed[trial.rel_dir] = f"its source {trial.source} did not complete"
                        count_done()
                    continue
                waiting.remove(trial)
                run_dir = out_dir / trial.rel_dir
                try:  # known only now that its source has finished: a refusal stops this trial, the others go on
                    trial = resolve(trial, out_dir)
                    completed = is_completed(run_dir)
                    if completed:
                        check_same_settings(run_dir, trial.config)
                except ExperimentError as err:
                    log.error("%s", err)
                    result.failed[trial.rel_dir] = str(err)
                    count_done()
                    continue
                if completed:
                    finished.add(trial.rel_dir)
                    result.skipped.append(trial.rel_dir)
                    count_done()
                    continue
                branch_from = None
                if trial.branch_of is not None and (out_dir / trial.branch_of / STATE_FILE).exists():
                    branch_from = str(out_dir / trial.branch_of)
                elif trial.branch_of is not None:
                    log.warning("%s runs from the start: %s saved no state (%s)", trial.rel_dir, trial.branch_of,
                                STATE_FILE)
                try:
                    running[pool.submit(run_trial, trial.config, str(run_dir), branch_from, trial.save_state)] = trial
                except BrokenProcessPool:  # a worker died since the last wait
                    waiting.insert(0, by_dir[trial.rel_dir])
                    pool = replace_pool(pool)
                    break
            show_counts()
            if not running:
                continue
            # Never wait without a timeout: a Ctrl-C or SIGTERM that lands in one of the pool's
            # threads instead of this one only runs its handler once this wait returns.
            done, _ = wait(running, timeout=SIGNAL_CHECK_S, return_when=FIRST_COMPLETED)
            if any([settle(future) for future in done]):  # a list: every one settled
                pool = replace_pool(pool)
        show_counts()  # the last trials' ends
    except KeyboardInterrupt:
        for future in running:
            future.cancel()
        stop_workers(list((getattr(pool, "_processes", None) or {}).values()))
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        bar.close()
        pool.shutdown(wait=True, cancel_futures=True)
    return result


def run_experiment(name: str, n: int, jobs: int, engine: str, out_dir: Path, scale_factor: float | None = None,
                   show_progress: bool = True, report_only: bool = False) -> tuple[SweepResult, Path]:
    """Run (or resume) experiment ``name`` into out_dir and write its report; returns the
    sweep's outcome and the path of report.md. scale_factor: --duration-scale (None: 1, or
    with report_only the scale out_dir was run at)."""
    from launch.report import write_report

    if name not in NAMES:
        raise ExperimentError(f"experiment must be one of {', '.join(NAMES)}, got {name!r}")
    out_dir = Path(out_dir)
    if report_only:  # of the trials in out_dir, at their scale
        if not (out_dir / SWEEP_MANIFEST).is_file():
            raise ExperimentError(f"{out_dir} holds no experiment ({SWEEP_MANIFEST}): nothing to report")
        recorded = read_manifest(out_dir)["duration_scale"]
        if scale_factor is not None and scale_factor != recorded:
            raise ExperimentError(f"{out_dir} holds trials at --duration-scale {recorded}, not {scale_factor}; "
                                  "leave --duration-scale out to report them")
        held = recorded_experiments(out_dir)
        if name != "all" and name not in held:
            raise ExperimentError(f"{out_dir} holds no {name} experiment (it holds: {', '.join(held) or 'none'}); "
                                  f"run `roombots experiment {name}` into it first")
        with sweep_lock(out_dir, "its report is rebuilt when it ends"):  # not from its half-written trials
            return SweepResult([], [], {}), write_report(out_dir, held)
    scale = Scale.for_defaults(1.0 if scale_factor is None else scale_factor)
    try:  # before the manifest commits out_dir to this scale
        trials = plan(name, range(n), scale, engine)
    except ValueError as err:  # a duration the runs refuse (--duration-scale 1e6: Type 2 for 8e9 s)
        raise ExperimentError(f"--duration-scale {scale.factor:g}: {err}") from None
    with sweep_lock(out_dir):
        write_manifest(out_dir, scale, experiments_of(name))
        result = run_trials(trials, out_dir, jobs, show_progress)
        return result, write_report(out_dir, experiments_of(name))
