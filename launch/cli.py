"""The `roombots` command line (also `python -m launch`)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import logging
import math
import os
import re
import signal
import sys
import time
from collections import Counter
from pathlib import Path
from typing import NoReturn

import numpy as np

from bus.runtime import (STOP_SIGNALS, check_writable, ignore_stop_signals_until_exit, log_debug_of_own_packages,
                         make_directory, robot_name, stop_signals_handled)
from bus.session import endpoint, existing_file
from bus.validate import RunCannotGoOn, missing_keys, non_negative, number_argument, positive_number
from launch.config import ENGINES, LEARNERS, WINDOWS_PER_ITERATION, Failure, Morphosis, RunConfig, default_perturbation_c
from launch.recorder import SWEEP_MANIFEST, OutDirBusy, RunRecorder, make_out_dir, run_in_progress, signals_deferred
from launch.render import LEAD_IN_S
from module_agent.cpg import CpgConfig
from module_agent.learners import SpsaConfig, make_learner
from module_agent.settings import sharing_a_stream
from reward_broadcaster.core import RewardConfig
from world_sim.model_builder import PhysicsConfig, build_robot, check_overlaps, place_bodies, reach_m
from world_sim.morphology import Morphology, MorphologyError, load_morphology
from world_sim.terrain import Terrain
from world_sim.world import WorldConfig


class EngineError(RuntimeError):
    """A process of the distributed engine failed; the message says which and how."""

RUN_EPILOG = """\
output files in DIR:
  config.json    every resolved setting, the seed, the robot (its morphology document), package versions
  rewards.csv    window,t_end_s,reward_m_s,kind (kind: plus, minus, random, frozen, or another learner's;
                 zenoh engine: unreported, a window whose start no module reported)
  theta.csv      scaled parameters of every module after every iteration
  events.jsonl   failures and other events with their sim time
  summary.json   online_velocity_cm_s (mean of the last 100 iterations), best_velocity_cm_s,
                 best_upright_velocity_cm_s (the best window without a fall), duration_s,
                 iterations, times_turned_over, realtime_factor (from tick 0), startup_s, ...
  learning.png   the learning curve: window rewards, velocity per iteration, best so far,
                 failures and falls (drawn at the end, also of a stopped run)

examples:
  roombots run                                     # Type 1 learns to walk for 2000 s (SPSA)
  roombots run --robot type2 --duration 4000
  roombots run --learner random --seed 3 --out runs/random3
  roombots run --fail spine@2000 --duration 4000 --freeze-on-fail
  roombots run --attach extra:spine.a.left@400 --detach left@800 --duration 1200
"""


_non_negative_float = number_argument(float, non_negative, "a number >= 0")
_positive_int = number_argument(int, lambda v: v >= 1, "an integer >= 1")
_non_negative_int = number_argument(int, non_negative, "an integer >= 0")
_tcp_port = number_argument(int, lambda v: 1 <= v <= 65535, "a TCP port, 1 to 65535")
_integer = number_argument(int, lambda v: True, "an integer")
_finite_number = number_argument(float, lambda v: True, "a finite number")


class FieldSetting:
    """The argparse type of FIELD=VALUE for a config dataclass's numeric fields (--physics,
    --cpg): the field's name is checked, and its value read as its default's type."""

    def __init__(self, config_class, label: str, option: str, own_options: dict[str, str] | None = None):
        self.label, self.option, self.own_options = label, option, own_options or {}
        self.defaults = config_class()
        self.fields = tuple(f.name for f in dataclasses.fields(config_class) if f.name not in self.own_options)

    def __call__(self, text: str) -> tuple[str, float | int]:
        name, equals, value = text.partition("=")
        if not equals:
            raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
        if name in self.own_options:
            raise argparse.ArgumentTypeError(f"{name} has its own option, {self.own_options[name]}")
        if name not in self.fields:
            raise argparse.ArgumentTypeError(f"no {self.label} field {name!r} (fields: {', '.join(self.fields)})")
        parse = _integer if isinstance(getattr(self.defaults, name), int) else _finite_number
        try:
            return name, parse(value)
        except argparse.ArgumentTypeError as error:
            raise argparse.ArgumentTypeError(f"{name} {error}") from None

    def option_of_fields(self) -> dict[str, str]:
        """field -> "--option field", for error messages; only names with an underscore, which
        no sentence uses as a word (a message may speak of friction, not of contact_timeconst_s)."""
        return {name: f"{self.option} {name}" for name in self.fields if "_" in name}

    def defaults_text(self, none_means: str = "") -> str:
        """FIELD=DEFAULT for every field, for --help (a default of None shown as ``none_means``)."""
        return ", ".join(f"{name}={none_means if value is None else f'{value:g}'}"
                         for name in self.fields for value in [getattr(self.defaults, name)])


PHYSICS_FIELDS_WITH_OWN_OPTION = {"timestep_s": "--physics-step", "position_gain_1_s": "--servo-position-gain",
                                  "velocity_gain_nm_s": "--servo-velocity-gain"}
PHYSICS_SETTING = FieldSetting(PhysicsConfig, "physics", "--physics", PHYSICS_FIELDS_WITH_OWN_OPTION)
"""The PhysicsConfig fields that --physics FIELD=VALUE sets."""
CPG_SETTING = FieldSetting(CpgConfig, "oscillator", "--cpg")
"""The CpgConfig fields (Table 1's fixed values) that --cpg FIELD=VALUE sets."""


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `roombots run` (shared with the experiment commands)."""
    parser.add_argument("--robot", default="type1",
                        help="type1, type2, type2star, chain:N, legged:S or a morphology JSON file (./NAME for a file named like one of those; default: type1)")
    parser.add_argument("--learner", default="spsa", choices=LEARNERS, help="learning strategy (default: spsa)")
    parser.add_argument("--duration", type=positive_number, default=2000.0, metavar="SECONDS",
                        help="simulated time to learn for, rounded down to whole reward windows (default: 2000 = 400 iterations of 5 s)")
    parser.add_argument("--terrain", type=_non_negative_float, default=0.0, metavar="A",
                        help="terrain amplitude a in metres of height a·cos(2.5y)·sin(2.5x); 0 is flat; at most "
                             "friction / 2.5 (0.4 m), above which its steepest slopes let a standing module slide "
                             "(default: 0)")
    parser.add_argument("--fail", action="append", default=[], metavar="MODULE@SECONDS",
                        help="lock MODULE's joints at their initial angles from SECONDS on (repeatable)")
    parser.add_argument("--freeze-on-fail", action="store_true",
                        help="freeze every learner at its current estimate from the first window after a failure")
    parser.add_argument("--attach", action="append", default=[], metavar="MODULE:PARENT.HALF.FACE@SECONDS",
                        help="plug a new module by its a.end connector into a free connector while the robot runs, "
                             "e.g. extra:spine.a.left@40; takes effect at the first iteration start at or after "
                             "SECONDS; the zenoh engine starts its process then (repeatable)")
    parser.add_argument("--detach", action="append", default=[], metavar="MODULE@SECONDS",
                        help="unplug a module with one connection (not the root) and take it away, like --attach "
                             "(repeatable)")
    parser.add_argument("--seed", type=_non_negative_int, default=0, help="root random seed (default: 0)")
    parser.add_argument("--engine", default="zenoh", choices=ENGINES,
                        help="zenoh: one process per module over Zenoh; inproc: everything in one process, same results (default: zenoh)")
    learning = parser.add_argument_group("learning (paper Table 1)")
    learning.add_argument("--spsa-a", type=positive_number, default=SpsaConfig.gain_a,
                          help="SPSA gain a for a reward in m/s (default: %(default)s, twice the paper's 0.00015 read for a reward in cm/s)")
    learning.add_argument("--spsa-c", type=positive_number, default=None,
                          help="SPSA perturbation c, scaled units (default: 0.025 up to 5 modules, else 0.05)")
    learning.add_argument("--spsa-epsilon", type=positive_number, default=SpsaConfig.max_step,
                          help="largest parameter step per iteration, scaled units (default: %(default)s)")
    learning.add_argument("--window", type=positive_number, default=RewardConfig.window_s, metavar="SECONDS",
                          help="reward window T; an iteration is two windows (default: %(default)s = two periods of 0.8 Hz; the paper: 2)")
    learning.add_argument("--settle", type=_non_negative_float, default=RewardConfig.settle_s, metavar="SECONDS",
                          help="unmeasured time at the start of each window (default: %(default)s)")
    learning.add_argument("--cpg", type=CPG_SETTING, action="append", default=[], metavar="FIELD=VALUE",
                          help="set a fixed oscillator value of module_agent.cpg.CpgConfig (repeatable; defaults: "
                          f"{CPG_SETTING.defaults_text()}), e.g. --cpg frequency_hz=1.0 --cpg w_motor_clock=0")
    sim = parser.add_argument_group("simulation")
    sim.add_argument("--control-period", type=positive_number, default=WorldConfig.control_period_s, metavar="SECONDS",
                     help="time between set-point updates (default: %(default)s)")
    sim.add_argument("--physics-step", type=positive_number, default=PhysicsConfig.timestep_s, metavar="SECONDS",
                     help="MuJoCo time step (default: %(default)s)")
    sim.add_argument("--servo-position-gain", type=positive_number, default=PhysicsConfig.position_gain_1_s,
                     metavar="PER_S", help="speed each servo's position loop commands per radian of set-point error, "
                     "rad/s per rad, up to the 2.62 rad/s limit (default: %(default)s)")
    sim.add_argument("--servo-velocity-gain", type=positive_number, default=PhysicsConfig.velocity_gain_nm_s,
                     metavar="NM_S", help="torque per unit of speed error of each servo's velocity loop, N·m per "
                     "rad/s, up to the 5 N·m limit (default: %(default)s; above about 4, at the 2 ms physics step, the "
                     "clamped loop chatters: see README, Servos)")
    sim.add_argument("--physics", type=PHYSICS_SETTING, action="append", default=[], metavar="FIELD=VALUE",
                     help="set another physical constant of world_sim.model_builder.PhysicsConfig, SI units "
                     f"(repeatable; defaults: {PHYSICS_SETTING.defaults_text(none_means='torque_limit_nm')}), "
                     "e.g. --physics restitution=0.2 --physics armature_kg_m2=0.02")


OPTION_OF_FIELD = {"duration_s": "--duration", "window_s": "--window", "settle_s": "--settle",
                   "control_period_s": "--control-period", "amplitude_m": "--terrain",
                   "gain_a": "--spsa-a", "perturbation_c": "--spsa-c", "max_step": "--spsa-epsilon",
                   **PHYSICS_FIELDS_WITH_OWN_OPTION, **PHYSICS_SETTING.option_of_fields(),
                   **CPG_SETTING.option_of_fields()}
"""The settings' field names and the options that set them, for error messages."""


def in_option_names(message: str, given: dict[str, str] | None = None) -> str:
    """A settings error in the command line's terms: each field name becomes its option.
    ``given``: more field -> option names, for fields the command line named itself, whose
    names are words a sentence may use: only the one a message begins with ('substeps must
    be ...') is its field."""
    first, _, rest = message.partition(" ")
    if given and first in given:
        return f"{given[first]} {in_option_names(rest)}"
    return re.sub(r"\b(" + "|".join(OPTION_OF_FIELD) + r")\b", lambda m: OPTION_OF_FIELD[m.group(1)], message)


def config_from_args(args: argparse.Namespace) -> tuple[RunConfig, Morphology]:
    """Resolve and validate the options; ValueError/MorphologyError name the bad value (by its option)."""
    try:
        return _config_from_args(args)
    except ValueError as err:
        # Also the one-word fields the user set (substeps, restitution), which OPTION_OF_FIELD
        # leaves alone since a sentence may use them as words.
        given = {name: f"{setting.option} {name}" for setting, pairs in ((CPG_SETTING, args.cpg),
                                                                          (PHYSICS_SETTING, args.physics))
                 for name, _ in pairs}
        raise ValueError(in_option_names(str(err), given)) from err


def named_path(text: str) -> str:
    """argparse type of --out: an empty one would be the working directory (or the default)."""
    if not text:
        raise argparse.ArgumentTypeError("must name a path, got ''")
    return text


@functools.lru_cache(maxsize=64)  # a sweep plans 170 runs of a few robots and settings
def mujoco_refuses(morphology: Morphology, terrain: Terrain, physics: PhysicsConfig) -> str | None:
    """Why MuJoCo cannot compile the robot with these settings (a module of 1e-12 kg), if it cannot."""
    try:
        build_robot(morphology, terrain, physics).compile()
    except ValueError as err:
        return " ".join(str(err).split())
    return None


def _config_from_args(args: argparse.Namespace) -> tuple[RunConfig, Morphology]:
    morphology = load_morphology(args.robot)
    failures = tuple(Failure.parse(text) for text in args.fail)
    named = Counter(failure.module for failure in failures)
    if twice := [module for module, times in named.items() if times > 1]:  # a locked module cannot fail again
        raise ValueError(f"--fail names module {twice[0]!r} more than once")
    if args.freeze_on_fail and not failures:
        raise ValueError("--freeze-on-fail: only with --fail (without a failure nothing is frozen)")
    morphosis = (*map(Morphosis.parse_attach, args.attach), *map(Morphosis.parse_detach, args.detach))
    c = args.spsa_c if args.spsa_c is not None else default_perturbation_c(len(morphology.modules))
    physics = PhysicsConfig(timestep_s=args.physics_step, position_gain_1_s=args.servo_position_gain,
                            velocity_gain_nm_s=args.servo_velocity_gain, **dict(args.physics))
    config = RunConfig(
        robot=args.robot,
        learner=args.learner,
        duration_s=args.duration,
        seed=args.seed,
        engine=args.engine,
        failures=failures,
        freeze_on_fail=args.freeze_on_fail,
        cpg=CpgConfig(**dict(args.cpg)),
        spsa=SpsaConfig(gain_a=args.spsa_a, perturbation_c=c, max_step=args.spsa_epsilon),
        world=WorldConfig(control_period_s=args.control_period, physics=physics, terrain=Terrain(amplitude_m=args.terrain)),
        reward=RewardConfig(window_s=args.window, settle_s=args.settle),
        morphosis=morphosis,
    )
    shapes = [(0, morphology)] + [(change.tick, shape) for change, shape in config.changes(morphology)]
    for _, shape in shapes:  # the robot as it starts, and after each module plugged in while it runs
        check_overlaps(shape, place_bodies(shape))
    refused = mujoco_refuses(morphology, config.world.terrain, config.world.physics)
    if refused:  # here, not once the run's files are written
        raise ValueError(f"MuJoCo cannot build the robot with these settings: {refused}")
    # Here, not in every module process: a learner of another package that cannot be imported or built.
    try:
        make_learner(config.learner, np.random.default_rng(), config.spsa)
    except ValueError:
        raise
    except Exception as err:  # a package's own code can fail in any way
        raise ValueError(f"the learner {config.learner!r} cannot be built: {type(err).__name__}: {err}") from None
    if (pair := sharing_a_stream({m for _, shape in shapes for m in shape.module_ids})) is not None:
        raise ValueError(f"modules {pair[0]!r} and {pair[1]!r} would draw the same random perturbations "
                         f"(their ids have the same CRC-32, which keys each module's random stream); rename one")
    terrain = config.world.terrain
    periods = max(terrain.periods_for(reach_m(shape)) for _, shape in shapes)
    if not terrain.flat and periods != terrain.periods:  # a height field the largest shape stays on
        config = dataclasses.replace(config, world=dataclasses.replace(
            config.world, terrain=dataclasses.replace(terrain, periods=periods)))
    for failure in failures:
        tick = config.failure_tick(failure)
        if tick >= config.n_ticks:
            raise ValueError(f"--fail {failure.module}@{failure.time_s:g}: not before the run ends at "
                             f"{config.n_ticks * config.control_period_s:g} s")
        present = [shape for start, shape in shapes if start <= tick][-1].module_ids
        if failure.module not in present:
            raise ValueError(
                f"--fail names module {failure.module!r}, which {args.robot} does not have at {failure.time_s} s "
                f"(modules: {', '.join(present)})"
            )
    return config, morphology


def whole_seconds(time_s: float) -> int:
    """The progress bar's simulated seconds: those reached, rounded down (round() would go half
    to even, showing window ends of 2.5 and 7.5 s as 2 and 8); a time within float error of a
    second counts as reached."""
    return math.floor(time_s + 1e-9)


LOG_BAR_INTERVAL_S = 30.0
"""How often a progress bar is redrawn into a stderr that is no terminal (a log file, a pipe,
CI): there each redraw adds a line's worth of text, where a terminal draws over the last."""


def bar_intervals() -> dict[str, float]:
    """tqdm's redraw intervals for a progress bar on stderr (s): at least mininterval apart, and
    maxinterval, after which its monitor thread redraws the bar anyway (tqdm's defaults on a
    terminal)."""
    return ({"mininterval": 0.1, "maxinterval": 10.0} if sys.stderr.isatty()
            else {"mininterval": LOG_BAR_INTERVAL_S, "maxinterval": LOG_BAR_INTERVAL_S})


class ProgressBar:
    """tqdm bar over simulated seconds with the learner's figures."""

    def __init__(self, total_s: float, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=whole_seconds(total_s), unit="s", desc="sim", disable=not enabled, dynamic_ncols=True,
                        bar_format="{desc} {n_fmt}/{total_fmt} s |{bar}| {elapsed}<{remaining} {postfix}",
                        **bar_intervals())

    def __call__(self, recorder: RunRecorder) -> None:
        """Show the recorder's latest reward; the best is the run's, a branch's continued rows
        too, as summary.json's best_velocity_cm_s."""
        rtf = recorder.live_realtime_factor
        self.bar.set_postfix_str(
            f"it {recorder.iterations} latest {recorder.rewards[-1] * 100:5.1f} cm/s "
            f"best {max(recorder.rewards) * 100:5.1f} cm/s "
            + (f"RTF {rtf:5.1f}x" if rtf is not None else "RTF     -"), refresh=False)
        self.bar.update(whole_seconds(recorder.sim_time_s) - self.bar.n)

    def logging_above(self):
        """A context in which the log's console lines are written above the bar (a bar that is
        not shown needs none)."""
        from tqdm.contrib.logging import logging_redirect_tqdm

        return contextlib.nullcontext() if self.bar.disable else logging_redirect_tqdm()

    def close(self) -> None:
        self.bar.close()


def run_dir_name(robot: str) -> str:
    """The start of a robot's run directories: a file's stem, a generator with _ for : (a
    colon in a path trips up scp and others), so that a bench's runs stay inside its --out
    whatever --robots names."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", Path(robot).stem)


def default_out_dir(config: RunConfig) -> Path:
    return Path("runs") / f"{run_dir_name(config.robot)}-{config.learner}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"


BY_HAND_COMMANDS = "by-hand.txt"
"""With --external-world or --external-modules: the commands the launcher prints for the
processes it waits for, one per line, to copy from (a log line wraps each in its time and level)."""
RUN_OUTPUTS = ("rewards.csv", "theta.csv", "events.jsonl", "summary.json", "learning.png", "world.json",
               "trace.mcap", "logs", "checkpoints", "state.pkl", "secure", BY_HAND_COMMANDS)
"""What a run writes into --out besides config.json."""


def prepare_out_dir(out_dir: Path) -> Path | None:
    """Make out_dir ready for a new run; ValueError, naming --out, if it cannot hold one.

    A run already there (a config.json written by `roombots run`) is renamed to
    OUT_DIR-<its start time>, so that the new run neither overwrites it nor leaves its files (a
    trace, logs) looking like the new run's; says so on stderr and returns that name, or None.
    A run that is still going there (its recorder holds the directory), a config.json that
    is not a run's, or a sweep's directory, is left alone and refused."""
    out_dir = out_dir.resolve()  # a name to rename, also for "."
    make_directory(out_dir, "--out")  # files can be refused in it: an earlier run is still set aside
    if (out_dir / SWEEP_MANIFEST).is_file():
        raise ValueError(f"--out {out_dir} holds a sweep ({SWEEP_MANIFEST}), not a run; give another directory")
    config = out_dir / "config.json"
    if not config.is_file():
        held = [name for name in RUN_OUTPUTS if (out_dir / name).exists()]
        if held:  # not a run's (it writes config.json first): the run would overwrite or append to them
            raise ValueError(f"--out {out_dir} holds {', '.join(held)} that no run wrote (it has no config.json); "
                             "give another directory")
        check_writable(out_dir, "--out")
        return None
    recorded = run_config_at(config)
    if recorded is None:
        raise ValueError(f"--out {out_dir} holds a config.json that no run wrote; give another directory")
    if run_in_progress(out_dir):
        raise ValueError(f"--out {out_dir} holds a run that is still going")
    stem = f"{out_dir.name}-{time.strftime('%Y%m%d-%H%M%S', time.localtime(started_unix_s(recorded, config)))}"
    target, n = out_dir.with_name(stem), 2
    while target.exists():
        target, n = out_dir.with_name(f"{stem}-{n}"), n + 1
    try:
        out_dir.rename(target)
        out_dir.mkdir()
    except OSError as err:  # a mount point, a parent that cannot be written
        raise ValueError(f"--out {out_dir} holds an earlier run that cannot be set aside as {target}: "
                         f"{err.strerror or err}") from None
    print(f"{out_dir} held an earlier run; it is now in {target}", file=sys.stderr)
    return target


def started_unix_s(recorded: dict, path: Path) -> float:
    """When the run of config.json ``path`` (read: ``recorded``) started: its started_unix_s,
    or for a config.json without one the file's last change (a copy's is the copy's)."""
    with contextlib.suppress(ValueError, TypeError, OverflowError):
        started = recorded.get("started_unix_s")
        time.localtime(started)  # a number of seconds that is a time
        return float(started)
    return path.stat().st_mtime


def run_config_at(path: Path) -> dict | None:
    """The config.json at path if RunRecorder wrote it, else None."""
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return None
    return None if missing_keys(config, ("run", "versions")) else config


def execute_run(config: RunConfig, morphology: Morphology, out_dir: Path, show_progress: bool,
                options=None, branch_from: Path | None = None, save_state: bool = False,
                draw_curve: bool = False) -> dict:
    """Run one experiment into out_dir and return its summary. On Ctrl-C (KeyboardInterrupt,
    raised on) or an error, out_dir still gets the summary of what ran.
    options: the zenoh engine's DistributedOptions (default ones if None). draw_curve: draw
    learning.png when the run ends, however it ends, while the run still holds out_dir.
    In-process only: branch_from, a run directory whose saved state this run continues;
    save_state, save this run's state at its end into out_dir (see ``launch.inproc``)."""
    if config.engine != "inproc" and (branch_from is not None or save_state):
        raise ValueError("only the inproc engine saves and continues run states")
    # From the run's own directory: a path relative to where the command ran leads nowhere from elsewhere.
    extra = {"branch_of": os.path.relpath(branch_from, out_dir)} if branch_from is not None else {}
    if config.engine == "zenoh":
        from launch.distributed import DistributedOptions

        options = (options or DistributedOptions()).with_port()
        extra["zenoh"] = dataclasses.asdict(options)
    progress = ProgressBar(config.n_windows * config.reward.window_s, show_progress)
    status, recorder = "completed", None
    try:
        # A stop while config.json and the headers are written comes once the recorder exists
        # to close them with a summary: a stop at any moment leaves the run's files complete.
        with signals_deferred():
            recorder = RunRecorder(out_dir, {"run": config.to_dict(), "morphology": morphology.to_dict(), **extra},
                                   WINDOWS_PER_ITERATION, config.reward.measured_s)
        with progress.logging_above():  # log lines (the commands to start by hand) not glued to the bar
            if config.engine == "inproc":
                from launch.inproc import STATE_FILE, run_inproc

                run_inproc(config, morphology, recorder, progress,
                           branch_from=None if branch_from is None else Path(branch_from) / STATE_FILE,
                           save_state_to=Path(out_dir) / STATE_FILE if save_state else None)
            else:
                from launch.distributed import run_distributed

                run_distributed(config, morphology, recorder, progress, options)
    except KeyboardInterrupt:
        status = "interrupted"
        raise
    except Exception:
        status = "failed"
        raise
    finally:
        with stop_signals_ignored():  # a first signal now would leave no summary of a run that ran
            try:
                if recorder is not None:  # else out_dir was busy or could not be written, and holds no run
                    summary = recorder.close(status=status, engine=config.engine, keep_directory_held=draw_curve)
            except OSError as err:
                if status == "completed":
                    raise
                print(f"{out_dir}: summary.json not written: {err}", file=sys.stderr)  # the run's own error goes on
            finally:
                progress.close()
                if draw_curve and recorder is not None:  # from summary.json, before out_dir may be set aside
                    plot_learning(out_dir)
                    recorder.release_directory()
    return summary


ZENOH_ONLY_OPTIONS = ("trace", "zenoh_port", "router", "name", "external_modules", "external_world", "secure",
                      "secure_listen", "restart_failed", "step_deadline")
"""The run options that only the zenoh engine has (their dest names)."""


def refuse(parser: argparse.ArgumentParser, message: str) -> NoReturn:
    """Exit 2 with one line for a value the run cannot use (argparse's own errors, for options
    it cannot parse, print the usage too, which would bury this line)."""
    parser.exit(2, f"{parser.prog}: error: {message}\n")


def stop_signals_ignored():
    """A context in which Ctrl-C and SIGTERM are ignored: the clean-up after a run is its stop,
    and a first signal landing in it would cut it short (files unfinished, children left
    running). Outside the main thread, which cannot set handlers, nothing changes."""
    return stop_signals_handled(signal.SIG_IGN)


@contextlib.contextmanager
def stopped_by_the_first_signal():
    """Within, the first Ctrl-C or SIGTERM raises KeyboardInterrupt and later ones are ignored,
    so that an impatient second one cannot cut the stop's clean-up short (the children
    stopped, the trace and summary finished, the learning curve drawn). The handlers before
    are restored after (the tests run commands in their own process)."""

    def stop(signum, _frame):
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    with stop_signals_handled(stop):
        yield


def cmd_run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    with stopped_by_the_first_signal():
        return _run(args, parser)


def _run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.engine == "inproc":
        given = [f"--{name.replace('_', '-')}" for name in ZENOH_ONLY_OPTIONS if getattr(args, name) not in (None, False)]
        if args.sync is not None:
            given.insert(0, f"--sync {args.sync}")
        if given:
            parser.error(f"{', '.join(given)}: only with --engine zenoh")
    elif args.router and (args.zenoh_port is not None or args.secure):
        parser.error("--router: not with --secure, which starts a router of its own" if args.secure else
                     "--router: not with --zenoh-port (every process connects to the given router)")
    elif args.secure_listen and not args.secure:
        parser.error("--secure-listen: only with --secure")
    elif args.zenoh_port is not None:
        from bus.session import tcp_port_in_use

        if tcp_port_in_use(args.zenoh_port):
            refuse(parser, f"--zenoh-port {args.zenoh_port}: the port is in use on 127.0.0.1")
    if args.secure_listen:
        from bus.session import tcp_listen_problem

        if (problem := tcp_listen_problem(args.secure_listen)) is not None:
            refuse(parser, f"--secure-listen {args.secure_listen}: the router cannot listen there ({problem})")
    try:
        config, morphology = config_from_args(args)
    except (ValueError, MorphologyError) as err:
        refuse(parser, str(err))
    from launch.distributed import DistributedOptions, router_refusal

    options = DistributedOptions(sync=args.sync or DistributedOptions.sync, trace=args.trace,
                                 restart_failed=args.restart_failed, port=args.zenoh_port, router=args.router,
                                 external_modules=args.external_modules, external_world=args.external_world,
                                 secure=args.secure, robot_name=args.name or DistributedOptions.robot_name,
                                 secure_listen=args.secure_listen, verbose=args.verbose,
                                 step_deadline_s=args.step_deadline or DistributedOptions.step_deadline_s)
    if (why := options.refusal(config)) is not None:
        refuse(parser, why)
    if options.router:  # before --out's earlier run is set aside
        try:
            why = router_refusal(options)
        except EngineError as err:  # no router answers: nothing ran, and --out is left as it was
            print(f"error: {err}", file=sys.stderr)
            return 1
        if why is not None:
            refuse(parser, why)
    # Absolute: the directory a run names "." may be set aside, and the process's working directory with it.
    out_dir = (Path(args.out) if args.out is not None else default_out_dir(config)).absolute()
    try:
        prepare_out_dir(out_dir)
    except ValueError as err:
        refuse(parser, str(err))
    if (note := duration_note(config)) is not None:
        print(f"note: {note}", file=sys.stderr)
    try:
        summary = execute_run(config, morphology, out_dir, show_progress=not args.no_progress, options=options,
                              draw_curve=True)
    except OutDirBusy as err:  # another run began there since prepare_out_dir looked
        refuse(parser, str(err))
    except KeyboardInterrupt:
        stopped_with(out_dir, options.sync, f"interrupted; results so far are in {out_dir}")
        return 130
    except EngineError as err:
        stopped_with(out_dir, options.sync, f"error: {err}")
        return 1
    except RunCannotGoOn as err:  # the physics, a module's oscillators or its learner
        stopped_with(out_dir, options.sync, f"error: {err}; results up to then are kept in {out_dir}")
        return 1
    except OSError as err:  # a full disk, say: the files hold what was written before
        stopped_with(out_dir, options.sync, f"error: {err}; results up to then are in {out_dir}")
        return 1
    with stop_signals_ignored():  # the run is complete: a signal now would only mark it interrupted
        if args.own_process:  # also once this block and cmd_run's have ended, until the process exits
            ignore_stop_signals_until_exit()
        print(
            f"{out_dir}: online velocity {_cm_s(summary['online_velocity_cm_s'])}, best "
            f"{_cm_s(summary['best_velocity_cm_s'])}, {summary['iterations']} iteration"
            f"{'' if summary['iterations'] == 1 else 's'}, {summary['realtime_factor']:.1f}x real time"
        )
        print_closing_warnings(summary, out_dir, options.sync)
    return 0


def duration_note(config: RunConfig) -> str | None:
    """What to say of a --duration that is no whole number of windows (the run is cut to the
    last whole one)."""
    runs_s = config.n_windows * config.reward.window_s
    if runs_s >= config.duration_s - 1e-9:
        return None
    return (f"--duration {config.duration_s:.10g} s is no whole number of {config.reward.window_s:.10g} s windows: "
            f"the run ends with the last whole one, at {runs_s:.10g} s")


def stopped_with(out_dir: Path, sync: str, why: str) -> None:
    """End a run that failed or was stopped: the closing warnings of what it wrote to
    summary.json (none if it wrote none), then ``why`` as the last line."""
    try:
        summary = json.loads((out_dir / "summary.json").read_text())
    except (OSError, ValueError):
        summary = {}
    print_closing_warnings(summary, out_dir, sync)
    print(why, file=sys.stderr)


def print_closing_warnings(summary: dict, out_dir: Path, sync: str) -> None:
    for warning in closing_warnings(summary, out_dir, sync):
        print(f"warning: {warning}", file=sys.stderr)


def closing_warnings(summary: dict, out_dir: Path, sync: str) -> list[str]:
    """What a run's closing line is followed by: the faults, late rewards and dropped messages
    that make a run differ from the one its seed gives (zenoh engine only)."""
    warnings = []
    logs = out_dir / "logs"
    if summary.get("module_faults"):
        warnings.append(f"{summary['module_faults']} time(s) a module process died or hung and its joints were "
                        f"locked (module_lost, module_unresponsive in {out_dir / 'events.jsonl'}; the processes' logs "
                        f"are in {logs})")
    if missed := {m: n for m, n in summary.get("module_missed_rewards", {}).items() if n}:
        why = ("so the run differs from the one its seed gives (a slow or stopped broadcaster; --step-deadline "
               "waits longer" if sync == "lockstep" else
               "(realtime waits half a control period for a reward; a slow or stopped broadcaster")
        warnings.append(f"a window's reward came too late for {', '.join(f'{m} ({n})' for m, n in missed.items())}, "
                        f"who skipped that update, {why}; module_missed_rewards in summary.json)")
    if lost := {m: n for m, n in summary.get("module_learning_lost", {}).items() if n}:
        warnings.append(f"the learner of {', '.join(f'{m} ({n})' for m, n in lost.items())} went back to an earlier "
                        "iteration: its process started again without its learning (a module restarted by hand takes "
                        "--resume to continue from its checkpoint; module_learning_lost in summary.json)")
    dropped = {"world": summary.get("world_dropped_messages", 0), "launcher": summary.get("launcher_dropped_messages", 0),
               "broadcaster": summary.get("broadcaster_dropped_messages", 0),
               **{f"module {m}": n for m, n in summary.get("module_dropped_messages", {}).items()}}
    if dropped := {who: n for who, n in dropped.items() if n}:
        warnings.append(f"{sum(dropped.values())} malformed or unexpected message(s) were dropped "
                        f"({', '.join(f'{who} {n}' for who, n in dropped.items())}: a process started twice, or "
                        f"another sender on the network?), so the run may differ from the one its seed gives; "
                        f"they are logged, rate-limited (the launcher's above, the other processes' in {logs})")
    return warnings


def _cm_s(velocity: float | None) -> str:
    """A summary's velocity for people; None (no window or iteration recorded) as n/a."""
    return "n/a" if velocity is None else f"{velocity:.1f} cm/s"


def plot_learning(out_dir: Path) -> None:
    """Draw the run's learning curve (DIR/learning.png). A run's files are its result: a plot
    that cannot be drawn is reported and the run keeps its exit status."""
    from launch.figures import plot_run

    try:
        plot_run(out_dir)
    except KeyboardInterrupt:
        print("learning curve not drawn (interrupted)", file=sys.stderr)
    except Exception as err:  # any plotting fault is reported, never fatal
        print(f"warning: learning curve not drawn: {err}", file=sys.stderr)


def stop_signal_pipe() -> int:
    """A file descriptor that becomes readable once SIGINT or SIGTERM has arrived, whichever of
    the process's threads the kernel hands the signal to (signal.pause would sleep on when it
    lands in one of Zenoh's). From then on both signals do nothing else: a launcher killed
    outright sends its children its parent-death signal once for each of its threads that exits."""
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda _signum, _frame: None)
    signal.set_wakeup_fd(write_end)
    return read_end


def router_endpoints(config) -> list[str]:
    """The endpoints a router of this Zenoh config listens on: listen/endpoints, a list or one
    per mode."""
    endpoints = json.loads(config.get_json("listen/endpoints"))
    return endpoints.get("router", []) if isinstance(endpoints, dict) else endpoints


def cmd_router(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import zenoh

    from bus.session import zenoh_config, zenoh_error_text

    if not args.listen and not args.zenoh_config:
        parser.error("give --listen ENDPOINT or a --zenoh-config FILE that sets listen/endpoints")
    try:
        config = zenoh_config(listen=args.listen, mode="router", config_file=args.zenoh_config)
    except ValueError as err:  # a bad config file
        refuse(parser, str(err))
    listen = router_endpoints(config)
    if not args.listen and listen == router_endpoints(zenoh.Config()):  # --listen may name them: that is a choice
        refuse(parser, f"{args.zenoh_config} leaves listen/endpoints at Zenoh's default, every interface's port "
                       "7447: give --listen ENDPOINT, or set the endpoints in the file")
    if not listen:
        refuse(parser, f"{args.zenoh_config} gives a router no listen/endpoints: give --listen ENDPOINT, or set "
                       "them in the file")
    stop_signalled = stop_signal_pipe()  # before exit_with_parent: a signal from now on is kept
    from bus.runtime import exit_with_parent

    exit_with_parent()  # the router of a --secure run goes with its launcher
    try:
        session = zenoh.open(config)
    except zenoh.ZError as err:  # an endpoint taken, or not of this host
        print(f"error: cannot start the router: {zenoh_error_text(err)}", file=sys.stderr)
        return 1
    print(f"Zenoh router {session.zid()} up, listening on {', '.join(listen)}; Ctrl-C stops it", file=sys.stderr)
    try:
        os.read(stop_signalled, 1)
    finally:
        session.close()
    return 0


def cmd_trace(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from bus.trace import check_main, summary_main

    return summary_main(args.file) if args.action == "summary" else check_main(args.file)


def cmd_bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    with stopped_by_the_first_signal():
        return _bench(args, parser)


def _bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from launch.bench import BENCH_HEADER, SCALING_HEADER, BenchError, run_bench, run_scaling, table
    from launch.experiments import make_config

    # Before any run: a bad robot (one `roombots run` refuses), a duration shorter than a window,
    # an --out that is no directory.
    if args.scaling and args.robots:
        refuse(parser, "--robots is not used with --scaling, which measures chains of its own")
    robots = args.robots or ([] if args.scaling else ["type1", "type2"])
    for option, duration_s in (("--duration", args.duration), ("--trace-duration", args.trace_duration)):
        try:
            RunConfig(duration_s=duration_s)
        except ValueError as err:
            refuse(parser, re.sub(r"\bduration_s\b", option, str(err)))
    try:
        for robot in robots:
            make_config("inproc", robot=robot, duration=args.duration)
        make_out_dir(Path(args.out))
    except (ValueError, MorphologyError) as err:
        refuse(parser, str(err))
    header, rows = (SCALING_HEADER if args.scaling else BENCH_HEADER), []
    try:
        if args.scaling:
            run_scaling(duration_s=args.duration, trace_duration_s=args.trace_duration, out_root=Path(args.out),
                        rows=rows)
        else:
            run_bench(robots=robots, duration_s=args.duration, trace_duration_s=args.trace_duration,
                      out_root=Path(args.out), rows=rows)
    except (KeyboardInterrupt, BenchError, EngineError, RunCannotGoOn, OSError, OutDirBusy) as err:
        if rows:  # what was measured before the stop
            print(table(header, rows))
        stopped = "interrupted" if isinstance(err, KeyboardInterrupt) else f"error: {err}"
        print(f"{stopped}; the runs so far are in {args.out}", file=sys.stderr)
        return 130 if isinstance(err, KeyboardInterrupt) else 1
    print(table(header, rows))
    return 0


EXPERIMENT_EPILOG = """\
experiments (paper section 5; seeds 0..N-1 per condition):
  morphology  Type 1 for 2000 s and Type 2 for 8000 s, SPSA and random search (Fig. 3a, 3b);
              random search's best gaits re-evaluated frozen (not in the paper)
  failure     Type 1, SPSA for 4000 s; the left leg or the spine module fails at 2000 s;
              with adaptation and with learning frozen at the failure (Fig. 3c)
  terrain     Type 1, SPSA for 2000 s on a = 0, 0.075, 0.15 m; final gaits re-evaluated
              frozen for 200 s (+30 s warm-up) on their own terrain, flat gaits on both
              rough terrains (Fig. 3d); a = 0 reuses the morphology Type 1 SPSA trials
  all         the three above

DIR/<experiment>/<condition>/seed<N>/ is an ordinary run directory; re-running the same
command skips completed trials. DIR also gets report.md (the paper's numbers next to ours),
results.csv (per-trial numbers) and one PNG per experiment. Learning settings are the
defaults of `roombots run`.

examples:
  roombots experiment all --trials 10 --out runs/paper
  roombots experiment morphology --trials 2 --duration-scale 0.05 --out runs/quick
"""


def cmd_experiment(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from launch.experiments import ExperimentError, run_experiment

    if args.report_only and (ignored := [f"--{name}" for name in ("trials", "jobs", "engine")
                                         if getattr(args, name) != parser.get_default(name)]):
        print(f"warning: {', '.join(ignored)}: ignored with --report-only, which reports every trial in {args.out}",
              file=sys.stderr)
    started = time.perf_counter()
    try:
        result, report = run_experiment(args.name, args.trials, args.jobs, args.engine, Path(args.out),
                                        args.duration_scale, show_progress=not args.no_progress,
                                        report_only=args.report_only)
    except ExperimentError as err:
        refuse(parser, str(err))
    except KeyboardInterrupt:
        if Path(args.out).is_dir():
            print(f"interrupted; finished trials are kept in {args.out}, re-run the command to continue",
                  file=sys.stderr)
        else:  # stopped while it planned the trials
            print(f"interrupted before any trial ran; {args.out} was not made", file=sys.stderr)
        return 130
    if args.report_only:
        print(f"report rebuilt from the trials in {args.out} (none run): {report}")
        return 0
    print(f"{len(result.completed)} trials run, {len(result.skipped)} already done, {len(result.failed)} failed "
          f"in {time.perf_counter() - started:.0f} s; report: {report}")
    for rel_dir, why in result.failed.items():
        print(f"  failed: {rel_dir}: {why}", file=sys.stderr)
    return 1 if result.failed else 0


def cmd_render(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from launch.render import RenderError, render_run

    try:
        info = render_run(Path(args.run_dir), Path(args.out), at_s=args.at, seconds=args.seconds, fps=args.fps,
                          width=args.width, height=args.height)
    except RenderError as err:
        refuse(parser, str(err))
    if info["unrecorded"]:
        robot = " and the robot's file as it is now" if "morphology" in info["unrecorded"] else ""
        print(f"warning: {args.run_dir}/config.json has no {', '.join(info['unrecorded'])} (written by an older "
              f"version): replayed with this version's defaults{robot}, which may not be what it ran with",
              file=sys.stderr)
    print(f"{info['video']}: {info['frames']} frames at {info['fps']} fps of θ after iteration {info['iteration']}; "
          f"stills: {info['stills']}")
    return 0


def cmd_plot(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from launch.figures import RunFileError, plot_run

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        refuse(parser, f"{run_dir}: no such directory" if not run_dir.exists() else f"{run_dir}: not a directory")
    missing = [name for name in ("config.json", "rewards.csv", "events.jsonl") if not (run_dir / name).is_file()]
    if missing:
        refuse(parser, f"{run_dir} is not a run directory: no {', '.join(missing)}")
    try:
        print(plot_run(run_dir))
    except RunFileError as err:
        refuse(parser, str(err))
    except (KeyError, TypeError, ValueError) as err:  # json.JSONDecodeError is a ValueError
        refuse(parser, f"{run_dir}: its files cannot be read ({type(err).__name__}: {err})")
    except OSError as err:  # a file it cannot read, or the learning.png it cannot write
        print(f"{parser.prog}: error: " + (f"{err.filename}: {err.strerror}" if err.filename else f"{run_dir}: {err}"),
              file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="roombots",
        description="Distributed online CPG gait learning for Roombots modular robots "
                    "(Christensen, Sproewitz, Ijspeert, SAB 2010).",
    )
    verbose_help = "debug logging, also of the processes that --engine zenoh starts"
    parser.add_argument("-v", "--verbose", action="store_true", help=verbose_help)
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    after_the_command = argparse.ArgumentParser(add_help=False)  # roombots run -v as well as roombots -v run
    after_the_command.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help=verbose_help)
    add_command = functools.partial(commands.add_parser, parents=[after_the_command])
    run = add_command("run", help="let a robot learn to walk", description="Let a robot learn to walk and record the run.",
                      epilog=RUN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(run)
    run.add_argument("--out", type=named_path, metavar="DIR", help="output directory (default: runs/ROBOT-LEARNER-sSEED-TIME)")
    run.add_argument("--no-progress", action="store_true", help="do not show the progress bar")
    run.add_argument("--sync", choices=("lockstep", "realtime"), default=None,
                     help="zenoh engine: lockstep is deterministic and as fast as the machine allows; "
                          "realtime paces the world to the wall clock and waits for nobody, but locks a module "
                          "that leaves a tick unanswered for --step-deadline (default: lockstep)")
    run.add_argument("--trace", action="store_true", help="zenoh engine: record every message to DIR/trace.mcap")
    run.add_argument("--zenoh-port", type=_tcp_port, default=None, metavar="PORT",
                     help="zenoh engine: loopback TCP port the world (with --secure: the router) listens on, for "
                          "attaching tools; not with --router (default: a free port)")
    run.add_argument("--router", metavar="ENDPOINT", default=None, type=endpoint,
                     help="zenoh engine: connect every process to this Zenoh router (see `roombots router`) in client mode")
    run.add_argument("--name", type=robot_name, default=None, metavar="NAME",
                     help="zenoh engine: the robot's name, which starts every message key (roombots/NAME/...) and is "
                          "every process's --robot; robots that share a router or network need names of their own "
                          "(with --router, a run whose name a launcher there already runs is refused) (default: robot)")
    run.add_argument("--external-modules", action="store_true",
                     help="zenoh engine: start no module processes; start them yourself with the commands it "
                          "prints (on other hosts: with --router, or --secure --secure-listen; alone they connect "
                          "to this host's loopback port)")
    run.add_argument("--external-world", action="store_true",
                     help="zenoh engine: start no world process; start it yourself (the launcher prints the command "
                          "and waits), or drive real modules with a process that serves the same keys")
    run.add_argument("--secure", action="store_true",
                     help="zenoh engine: put the robot behind a router with user/password authentication and access "
                          "control: each module may publish only its own set-points, status and outgoing clock links")
    run.add_argument("--secure-listen", metavar="ENDPOINT", default=None, type=endpoint,
                     help="zenoh engine, with --secure: let the router listen here too, for modules on other hosts, "
                          "e.g. tcp/0.0.0.0:7448 (it always listens on 127.0.0.1)")
    run.add_argument("--restart-failed", action="store_true",
                     help="zenoh engine: restart a module or broadcaster process that dies; a module resumes "
                          "from its last checkpoint (DIR/checkpoints) and the world unlocks its joints. Only "
                          "processes the launcher started: with --external-modules, the broadcaster")
    run.add_argument("--step-deadline", type=positive_number, default=None, metavar="SECONDS",
                     help="zenoh engine: longest wall time the world waits for a module's set-points (realtime: "
                          "longest a tick may go unanswered) before it locks the module as unresponsive; in "
                          "lockstep the modules wait half as long for a neighbour's clock and 3/4 as long for a "
                          "window's reward (default: 2, for a loaded host or a slow network more)")
    run.set_defaults(handler=cmd_run, parser=run)

    router = add_command("router", help="run a Zenoh router for robots spread over several hosts",
                         description="Run a Zenoh router; processes on other hosts connect to it with "
                                     "--connect ENDPOINT (and `roombots run --router ENDPOINT`).")
    router.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    router.add_argument("--zenoh-config", type=existing_file, default=None, metavar="FILE",
                        help="Zenoh JSON5 configuration to start from (authentication, access control, ...); its "
                             "mode is router and its multicast scouting off, whatever the file says; without --listen it "
                             "must set listen/endpoints")
    router.set_defaults(handler=cmd_router, parser=router)

    trace = add_command("trace", help="inspect a trace.mcap written by `run --trace`",
                        description="Inspect a trace written by `roombots run --engine zenoh --trace`.")
    trace.add_argument("action", choices=("summary", "check"), metavar="{summary,check}",
                       help="summary: per-key message counts, rates (per second of wall clock between the trace's "
                            "first and last message: a lockstep run outpaces real time) and bytes; check: exit 1 unless every clock "
                            "message went to a physical neighbour and every module exchanged clocks with all its neighbours")
    trace.add_argument("file", type=Path, help="the trace.mcap file")
    trace.set_defaults(handler=cmd_trace, parser=trace)

    bench = add_command("bench", help="measure in-process against Zenoh lockstep speed",
                        description="Run each robot with --engine inproc and --engine zenoh --sync lockstep "
                                    "and print real-time factors, their ratio, messages and bytes per tick "
                                    "and tick times. Figures are measured, never asserted.")
    bench.add_argument("--robots", nargs="+", help="robots to measure (default: type1 type2); not with --scaling")
    bench.add_argument("--duration", type=positive_number, default=60.0, metavar="SECONDS",
                       help="simulated seconds per timed run (default: %(default)s)")
    bench.add_argument("--trace-duration", type=positive_number, default=10.0, metavar="SECONDS",
                       help="simulated seconds of the traced run that counts messages (default: %(default)s)")
    bench.add_argument("--scaling", action="store_true",
                       help="instead: Zenoh lockstep chains of 2, 5, 10, 20 and 30 modules, with traffic per module")
    bench.add_argument("--out", type=named_path, default="runs/bench", metavar="DIR", help="where the runs go (default: runs/bench)")
    bench.set_defaults(handler=cmd_bench, parser=bench)

    experiment = add_command("experiment", help="run the paper's experiments: figures, numbers, statistics",
                             description="Run (or resume) an experiment of the paper's section 5 and write "
                                         "its figures, report.md and results.csv.",
                             epilog=EXPERIMENT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    experiment.add_argument("name", choices=("morphology", "failure", "terrain", "all"), help="which experiment")
    experiment.add_argument("--trials", type=_positive_int, default=10, metavar="N",
                            help="independent trials per condition, seeds 0..N-1 (default: %(default)s)")
    experiment.add_argument("--jobs", type=_positive_int, default=os.cpu_count() or 1, metavar="J",
                            help="trials run in parallel (default: the number of CPUs, %(default)s)")
    experiment.add_argument("--engine", default="inproc", choices=ENGINES,
                            help="engine of every trial; both give the same results (default: inproc)")
    experiment.add_argument("--out", type=named_path, default="runs/experiments", metavar="DIR",
                            help="where the trials, figures and report go (default: %(default)s)")
    experiment.add_argument("--duration-scale", type=positive_number, default=None, metavar="X",
                            help="multiply every duration, failure time and averaging interval by X, rounded to "
                                 "whole iterations (at least one), e.g. 0.01 for a quick look; the re-evaluations' "
                                 "30 s lead-in stays; a DIR holds one scale only (default: 1, the paper's protocol)")
    experiment.add_argument("--report-only", action="store_true",
                            help="run nothing; write the report of the trials completed so far in DIR, at "
                                 "the scale they were run at")
    experiment.add_argument("--no-progress", action="store_true", help="do not show the progress bar")
    experiment.set_defaults(handler=cmd_experiment, parser=experiment)

    render = add_command("render", help="render a run's learned gait to MP4 and a strip of stills",
                         description="Replay a run's learned gait (learners frozen) in a fresh world and "
                                     "render it headless with MuJoCo to FILE.mp4 and FILE.png (stills).")
    render.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (config.json, theta.csv)")
    render.add_argument("--out", type=named_path, required=True, metavar="FILE.mp4", help="the video to write; stills go to FILE.png")
    render.add_argument("--at", type=_non_negative_float, default=None, metavar="SECONDS",
                        help="use θ of the last iteration ending at or before this run time, and the modules failed "
                             "by then (default: the final θ)")
    render.add_argument("--seconds", type=positive_number, default=10.0,
                        help=f"length of the clip, which starts {LEAD_IN_S:g} s into the replay, once the gait has "
                             "built up from rest (default: %(default)s)")
    render.add_argument("--fps", type=_positive_int, default=25,
                        help="frames per second, a divisor of the control rate (50 at the default 20 ms): frames fall "
                             "on control ticks (default: %(default)s)")
    render.add_argument("--width", type=_positive_int, default=640, help="frame width, a multiple of 8, at most 1280 (default: %(default)s)")
    render.add_argument("--height", type=_positive_int, default=480, help="frame height, a multiple of 8, at most 720 (default: %(default)s)")
    render.set_defaults(handler=cmd_render, parser=render)

    plot = add_command("plot", help="draw a run's learning curve (RUN_DIR/learning.png)",
                       description="Draw a run's learning curve from its files, also of a run that is "
                                   "unfinished or still running: every window's reward, the velocity per "
                                   "iteration, the best window so far, failures, morphosis and falls. "
                                   "`roombots run` draws it when it ends.")
    plot.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (config.json, rewards.csv, events.jsonl)")
    plot.set_defaults(handler=cmd_plot, parser=plot)
    return parser


def _interrupt(signum, _frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None, own_process: bool = False) -> int:
    """The command line; ``own_process``: the process ends when it returns (launch.entry), so
    that a completed run can ignore signals from its summary line to the process's exit."""
    # SIGTERM takes the same path as Ctrl-C: results flushed, children stopped.
    signal.signal(signal.SIGTERM, _interrupt)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.own_process = own_process
    if args.command is None:  # argparse would only say that one is required, not which there are
        parser.print_help(sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s launcher %(name)s: %(message)s")
    log_debug_of_own_packages(args.verbose)
    try:
        return args.handler(args, args.parser)
    except KeyboardInterrupt:  # before anything started (each command reports a stop of what it ran itself)
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `roombots trace summary T | head`: the reader has all it wants
        # Python flushes stdout again at exit, into the same closed pipe; point it at /dev/null.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a shell tool killed by the broken pipe
