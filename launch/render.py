"""`roombots render`: replay a run's learned gait headless and write an MP4 and a strip of stills.

The gait is θ of every module from the run's theta.csv (the final estimate, or the last one
at or before a given time), run with frozen learners in a fresh in-process world with the
run's robot, terrain and physics. Modules that had failed by then, or whose process had died or
hung and not come back, are locked from the start.
The clip begins LEAD_IN_S after the replay's start, once the oscillators have grown from rest.
Frames come from MuJoCo's offscreen renderer (EGL unless MUJOCO_GL says otherwise), the
camera following the robot's centre of mass; the MP4 is encoded by imageio's ffmpeg.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bus.runtime import make_directory, written_then_renamed
from bus.validate import Diverged, finite_number, missing_keys
from launch.recorder import Gait, read_gait, run_in_progress, theta_damage
from module_agent.cpg import GAIT_BUILD_UP_S, N_MOTORS

if TYPE_CHECKING:
    from launch.config import RunConfig
    from world_sim.morphology import Morphology

STILLS = 6
LEAD_IN_S = GAIT_BUILD_UP_S
"""Seconds of the replay before the first frame; a clip from rest would show a robot still
building up its gait."""


class RenderError(RuntimeError):
    """The run cannot be rendered as asked; the message says why."""


def headless_gl() -> None:
    """Use EGL for offscreen rendering unless MUJOCO_GL chose a backend. MuJoCo picks its GL
    backend when it is imported, so when it was imported without MUJOCO_GL (its default, GLFW,
    needs a display) the EGL context class is put in place here."""
    chosen = os.environ.get("MUJOCO_GL")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        from mujoco.rendering.classic import gl_context  # newer mujoco
    except ImportError:
        from mujoco import gl_context

    if chosen is None and getattr(gl_context, "_MUJOCO_GL", "egl") == "":
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext


def gait_at(run_dir: Path, at_s: float | None) -> Gait:
    """read_gait, with RenderError for a theta.csv that cannot be read."""
    try:
        return read_gait(run_dir, at_s)
    except (OSError, ValueError, KeyError, TypeError) as err:  # TypeError: a short row's missing values
        raise RenderError(f"{run_dir / 'theta.csv'} cannot be read: {getattr(err, 'strerror', None) or err}") from None


def check_gait_recorded(run_dir: Path, at_s: float | None) -> None:
    """RenderError if the run's final gait is wanted (at_s None) and theta.csv no longer holds
    the rows its summary.json counted: read_gait would give an earlier θ, or the initial one,
    as the learned gait."""
    if at_s is not None or run_in_progress(run_dir):  # a run going on (a sweep's rerun) has a stale summary
        return
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return  # a run killed before its summary
    problem = theta_damage(run_dir, summary) if isinstance(summary, dict) else None
    if problem:
        raise RenderError(f"{run_dir}: {problem}, so its last gait may not be there; --at SECONDS replays "
                          "an earlier one")


def recorded_config(run_dir: Path) -> dict:
    """config.json: the run's settings ("run") and robot as it recorded them."""
    try:
        recorded = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError) as err:
        raise RenderError(f"{run_dir} is not a run directory (config.json: {err})") from None
    if missing_keys(recorded, ("run",)):
        raise RenderError(f"{run_dir} is not a run directory (config.json: no run)")
    return recorded


def ran_until_s(run_dir: Path, planned_s: float) -> float:
    """The robot time (s) the run reached: planned_s for a completed run (its last reward may
    have been lost, and summary.json's duration_s is the last reward's end) or one without a
    readable summary (one still going, or killed), else summary.json's duration_s."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        reached, status = summary["duration_s"], summary.get("status")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return planned_s
    if status == "completed" or not finite_number(reached):
        return planned_s
    return float(reached)


def faulted_by(run_dir: Path, when_s: float) -> dict[str, tuple[float, ...] | None]:
    """Modules whose process had died or hung by when_s (events.jsonl's module_lost or
    module_unresponsive) and had not rejoined since, each with the joint angles (rad) the run
    held it locked at (None where the event names none: runs before it did, or a module
    already failed by --fail, which stays at its initial angles). Empty for a run without
    readable events."""
    from launch.recorder import MODULE_FAULT_EVENTS
    from launch.run_stats import read_events

    down: dict[str, tuple[float, ...] | None] = {}
    try:
        for event in read_events(run_dir):
            if event["t_s"] > when_s + 1e-9:
                continue
            if event["event"] in MODULE_FAULT_EVENTS:
                angles = event.get("angles_rad")
                valid = (isinstance(angles, list) and len(angles) == N_MOTORS
                         and all(finite_number(a) for a in angles))
                down[event["module"]] = tuple(map(float, angles)) if valid else None
            elif event["event"] == "module_rejoined":
                down.pop(event["module"], None)
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return dict(sorted(down.items()))


@dataclass(frozen=True)
class Replay:
    """What `render` replays: a frozen in-process run of the gait on the robot as it was then."""
    config: RunConfig
    morphology: Morphology
    gait: Gait
    failed: tuple[str, ...]
    """Modules failed by then, or whose process had died or hung, locked from the start."""
    locked_at: dict[str, tuple[float, ...]]
    """The joint angles (rad) of those among them the run locked elsewhere than at their
    initial angles (a process that died or hung)."""
    unrecorded: tuple[str, ...]
    """Settings (dotted names) the run's config.json lacks, replayed at this version's defaults,
    and "morphology" if it lacks the robot's document (then rebuilt from its file as it is now)."""


def replay_of(run_dir: Path, at_s: float | None, seconds: float) -> Replay:
    """The replay of the run's gait at at_s (None: its final gait), at least `seconds` long."""
    from launch.config import settings_missing_from
    from launch.experiments import run_config_from_dict
    from module_agent.learners import check_scaled
    from world_sim.morphology import load_morphology, parse_morphology

    recorded = recorded_config(run_dir)
    run = recorded["run"]
    try:
        # Replayed frozen whatever learned: a learner of a package not installed here is no reason to refuse.
        config = run_config_from_dict({**run, "learner": "frozen"} if isinstance(run, dict) else run)
        # The robot as the run recorded it (its file may have changed or gone since); older
        # runs recorded only its name, and are rebuilt from --robot.
        document = recorded.get("morphology")
        morphology = (parse_morphology(document, str(run_dir / "config.json")) if isinstance(document, dict)
                      else load_morphology(config.robot))
    # MorphologyError is a ValueError; AttributeError: a field of another JSON type ("run": [])
    except (ValueError, TypeError, KeyError, OverflowError, AttributeError) as err:
        raise RenderError(f"{run_dir / 'config.json'} holds settings this version cannot run: {err}") from None
    planned_s = config.n_windows * config.reward.window_s  # --duration rounded down to whole windows
    ended_s = ran_until_s(run_dir, planned_s)
    if at_s is not None and at_s > ended_s + 1e-9:
        stopped = "" if ended_s == planned_s else f" (it stopped before its {planned_s:g} s)"
        raise RenderError(f"--at {at_s:g} is after the run's end at {ended_s:g} s{stopped}")
    gait = gait_at(run_dir, at_s)
    check_gait_recorded(run_dir, at_s)
    when = gait.t_s if at_s is None else at_s  # a stopped run's last gait: what had happened by then
    failed_here = {f.module for f in config.failures if f.time_s <= when}  # at their initial angles
    faulted = faulted_by(run_dir, when)
    failed = (*failed_here, *faulted)
    window_s = config.reward.window_s
    duration = max(window_s, math.ceil(seconds / window_s) * window_s)
    shapes = [morphology]
    for change, shape in config.changes(morphology):  # the robot as it was then
        shapes.append(shape)
        if change.tick * config.control_period_s <= when:
            morphology = shape
    strangers = sorted(set(gait.theta).difference(*(shape.module_ids for shape in shapes)))
    if strangers:  # a theta.csv of another run, or edited by hand
        raise RenderError(f"{run_dir / 'theta.csv'} holds θ of {', '.join(strangers)}, which the run's robot never had")
    theta = {m: t for m, t in {**(config.initial_theta or {}), **gait.theta}.items() if m in morphology.module_ids}
    for module_id, module_theta in theta.items():  # damaged by hand or by a disk; a learner would refuse it
        try:
            check_scaled(f"its θ of module {module_id}", list(module_theta))
        except ValueError as err:
            raise RenderError(f"{run_dir}: {err}, so it cannot be replayed") from None
    try:
        frozen = dataclasses.replace(config, duration_s=duration, failures=(), freeze_on_fail=False,
                                     initial_theta=theta or None, engine="inproc", morphosis=())
    except ValueError as err:  # a replay too long to run
        raise RenderError(f"--seconds {seconds:g}: too long to replay ({err})") from None
    unrecorded = (*settings_missing_from(recorded["run"]), *(() if isinstance(document, dict) else ("morphology",)))
    locked_at = {m: angles for m, angles in faulted.items()
                 if angles is not None and m not in failed_here and m in morphology.module_ids}
    return Replay(frozen, morphology, gait, tuple(sorted({m for m in failed if m in morphology.module_ids})),
                  locked_at, unrecorded)


def check_frame_rate(fps: int, control_period_s: float) -> None:
    """RenderError unless frames fall on control ticks (the replay steps the world a control
    period at a time): at other rates the frames would be unevenly spaced in robot time."""
    ticks_per_frame = 1.0 / (fps * control_period_s)
    if round(ticks_per_frame) < 1 or abs(ticks_per_frame - round(ticks_per_frame)) > 1e-6:
        ticks_per_s = 1.0 / control_period_s
        rates = [str(n) for n in range(1, int(round(ticks_per_s)) + 1)
                 if abs(ticks_per_s / n - round(ticks_per_s / n)) < 1e-6][::-1]
        raise RenderError(f"--fps {fps}: frames must fall on the control ticks, {ticks_per_s:g} a second; "
                          f"use one of {', '.join(rates) or 'none (the control period is no whole fraction of 1 s)'}")


def mp4_is_whole(path: Path) -> bool:
    """Whether an MP4 file is whole: its top-level boxes (ISO 14496-12) fill it to the byte
    and hold the media (mdat) and its index (moov), which ffmpeg writes last."""
    seen, size = set(), os.path.getsize(path)
    with open(path, "rb") as f:
        at = 0
        while at < size:
            f.seek(at)
            header = f.read(16)
            if len(header) < 8:
                return False
            length, kind = int.from_bytes(header[:4], "big"), header[4:8]
            if length == 1 and len(header) == 16:
                length = int.from_bytes(header[8:16], "big")
            elif length == 0:
                length = size - at
            if length < 8:
                return False
            seen.add(kind)
            at += length
    return at == size and {b"moov", b"mdat"} <= seen


@contextlib.contextmanager
def written_whole(out: Path):
    """A path beside out to write to, opened once first (ffmpeg that cannot open it says so
    only on stderr, and a short clip raises nothing), that becomes out once the block ends: a
    file whose writing fails or is interrupted leaves no torn file, nor an earlier file of that
    name overwritten. RenderError if it cannot be written."""
    try:
        make_directory(out.parent, "--out's directory")
    except ValueError as err:
        raise RenderError(str(err)) from None
    try:
        with written_then_renamed(out) as partial:
            with open(partial, "wb"):
                pass
            yield partial
    except OSError as err:  # it cannot be made, or ffmpeg could not write it (it says why on stderr)
        raise RenderError(f"{out} cannot be written: {err.strerror or err}") from None


MACRO_BLOCK = 8
"""Pixels: the frame's width and height must be multiples of it (H.264's macro blocks, as imageio writes them)."""


def render_run(run_dir: Path, out: Path, at_s: float | None = None, seconds: float = 10.0, fps: int = 25,
               width: int = 640, height: int = 480) -> dict:
    """Write out (MP4) and out with .png (a strip of still frames); returns what was rendered,
    with "unrecorded": the settings the run's config.json lacks, replayed at today's defaults."""
    run_dir, out = Path(run_dir), Path(out)
    if not (seconds > 0 and fps > 0):
        raise RenderError(f"seconds and fps must be > 0, got {seconds} and {fps}")
    if out.suffix.lower() != ".mp4":
        raise RenderError(f"--out must name an .mp4 file, got {out}")
    if out.is_dir():
        raise RenderError(f"--out {out} is a directory: name an .mp4 file")
    if width % MACRO_BLOCK or height % MACRO_BLOCK:  # ffmpeg would resize the frames, with a warning of its own
        raise RenderError(f"--width and --height must be multiples of {MACRO_BLOCK} (the video's macro block), "
                          f"got {width}×{height}")
    headless_gl()
    import imageio.v2 as imageio
    import mujoco

    from module_agent.settings import build_controller
    from world_sim.world import World

    replay = replay_of(run_dir, at_s, LEAD_IN_S + seconds)
    check_frame_rate(fps, replay.config.control_period_s)
    config, morphology, gait, failed = replay.config, replay.morphology, replay.gait, replay.failed
    try:
        world = World(morphology, config.world)
    except ValueError as err:  # MuJoCo refuses the model (a module of 1e-12 kg, edited in by hand)
        raise RenderError(f"{run_dir / 'config.json'} holds settings this version cannot run: "
                          f"{' '.join(str(err).split())}") from None
    if width > world.model.vis.global_.offwidth or height > world.model.vis.global_.offheight:
        raise RenderError(f"frame size {width}×{height} exceeds the model's offscreen buffer "
                          f"{world.model.vis.global_.offwidth}×{world.model.vis.global_.offheight}")
    for module_id in failed:
        world.lock_module(module_id, replay.locked_at.get(module_id))
    neighbours = morphology.neighbours()
    settings = config.controller_settings()
    controllers = {m: build_controller(m, neighbours[m], settings) for m in morphology.module_ids}

    n_frames = max(1, round(seconds * fps))
    frame_times = LEAD_IN_S + np.arange(n_frames) / fps
    renderer = mujoco.Renderer(world.model, height, width)
    try:
        # Shadows and reflections cost ~20x the frame time in a software (llvmpipe) GL context.
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        with written_whole(out) as clip:
            with contextlib.closing(imageio.get_writer(clip, fps=fps, codec="libx264", quality=8, macro_block_size=MACRO_BLOCK,
                                                       format="FFMPEG")) as writer:
                try:
                    frames, stills = film(world, controllers, config.n_ticks, renderer, writer, frame_times)
                except Diverged as err:  # as the run did (--cpg gamma=1000, say): written_whole keeps no clip
                    raise RenderError(f"{run_dir}: its gait cannot be replayed: {err}") from None
            if not mp4_is_whole(clip):  # ffmpeg's exit status is not passed on: a failed end raises nothing
                raise RenderError(f"{out} cannot be written: ffmpeg left the clip unfinished (it says why above)")
    finally:
        renderer.close()
    strip = out.with_suffix(".png")
    try:
        with written_whole(strip) as partial_strip:
            # Two parts of the path: a sweep's trial directories are all named seedN.
            write_strip(partial_strip, stills, f"{'/'.join(Path(run_dir).resolve().parts[-2:])}: θ after iteration "
                        f"{gait.iteration}, at {gait.t_s:g} s of the run" + (f", {', '.join(failed)} failed" if failed else ""))
    except RenderError as err:
        raise RenderError(f"{err}; the clip is in {out}") from None
    return {"video": str(out), "stills": str(strip), "frames": frames, "fps": fps, "iteration": gait.iteration,
            "theta_t_s": gait.t_s, "failed": list(failed), "unrecorded": list(replay.unrecorded)}


def film(world, controllers: dict, n_ticks: int, renderer, writer,
         frame_times: np.ndarray) -> tuple[int, list[tuple[float, np.ndarray]]]:
    """Run the frozen controllers on the world for up to n_ticks, writing a frame at each of
    frame_times (s of robot time, on control ticks) with a camera that follows the centre of
    mass; returns the frames written and STILLS of them, evenly spread, with their times."""
    import mujoco

    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.distance, camera.azimuth, camera.elevation = 1.0, 135.0, -25.0
    n_frames = len(frame_times)
    stills_at = set(np.linspace(0, n_frames - 1, min(STILLS, n_frames)).round().astype(int).tolist())
    stills: list[tuple[float, np.ndarray]] = []
    clocks: dict[str, tuple[float, float]] = {}
    frame = 0
    for tick in range(n_ticks + 1):
        while frame < n_frames and world.sim_time_s >= frame_times[frame] - 1e-9:
            camera.lookat[:] = world.com()
            renderer.update_scene(world.data, camera=camera)
            image = renderer.render()
            writer.append_data(image)
            if frame in stills_at:
                stills.append((world.sim_time_s, image.copy()))
            frame += 1
        if frame >= n_frames or tick == n_ticks:
            break
        new_clocks = {}
        for module_id, controller in controllers.items():
            inputs = {n: clocks[n] for n in controller.neighbours if n in clocks}
            output = controller.on_tick(tick, inputs)
            world.set_targets(module_id, output.setpoints_rad)
            new_clocks[module_id] = output.clock
        clocks = new_clocks
        world.step()
    return frame, stills


def write_strip(path: Path, stills: list[tuple[float, np.ndarray]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(stills), figsize=(3 * len(stills), 2.6), squeeze=False)
    for ax, (t, image) in zip(axes[0], stills):
        ax.imshow(image)
        ax.set_title(f"replay at {t:.2f} s", fontsize=9)
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
