"""`roombots render`: a learned gait replayed headless to an MP4 and a strip of stills."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest

import launch.render
from launch.cli import main
from launch.render import RenderError, gait_at, replay_of
from module_agent.cpg import CpgConfig
from world_sim.terrain import Terrain
from tests.in_process_cli import roombots_here


def roombots(*args: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launch", *args], capture_output=True, text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "run"
    done = roombots("run", "--engine", "inproc", "--duration", "8", "--window", "2", "--fail", "left@6", "--out", str(out),
                    "--no-progress")  # 2 s windows: iterations end at 4 and 8 s
    assert done.returncode == 0, done.stderr
    return out


def test_clip_has_its_frames_and_they_move(run_dir, tmp_path, capsys, monkeypatch):
    video, titles = tmp_path / "clip.mp4", []
    write_strip = launch.render.write_strip
    monkeypatch.setattr(launch.render, "write_strip",
                        lambda path, stills, title: (titles.append(title), write_strip(path, stills, title)))
    code = main(["render", str(run_dir), "--out", str(video), "--seconds", "1", "--fps", "10",
                 "--width", "320", "--height", "240"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "θ after iteration 2" in out and "warning" not in err
    # The run's directory and the one above: a sweep's trials are all named seedN.
    assert titles == [f"{run_dir.parent.name}/run: θ after iteration 2, at 8 s of the run, left failed"]
    frames = [np.asarray(f, dtype=np.int16) for f in imageio.get_reader(video)]
    assert len(frames) == 10
    assert frames[0].shape == (240, 320, 3)
    # A robot that walks changes each 320×240 frame by several grey levels on average; one still
    # growing from rest (a clip without the lead-in) by less than 1.
    assert all(np.abs(a - b).mean() > 1 for a, b in zip(frames, frames[1:]))
    strip = video.with_suffix(".png")
    assert strip.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_theta_and_failures_at_a_given_time(run_dir):
    assert gait_at(run_dir, 3.9).iteration == 0 and gait_at(run_dir, 3.9).theta == {}
    assert gait_at(run_dir, 4.0).iteration == 1
    final = gait_at(run_dir, None)
    assert final.iteration == 2 and set(final.theta) == {"spine", "front", "hind", "left", "right"}
    replay = replay_of(run_dir, 5.0, seconds=1.0)
    config = replay.config
    assert replay.failed == () and config.learner == "frozen" and config.initial_theta == replay.gait.theta
    assert config.world.terrain.amplitude_m == 0.0 and config.failures == () and replay.unrecorded == ()
    assert replay_of(run_dir, None, seconds=1.0).failed == ("left",)
    with pytest.raises(RenderError, match="--at 9 is after the run's end at 8 s"):
        replay_of(run_dir, 9.0, seconds=1.0)


def test_a_run_stopped_before_its_failure_is_replayed_without_it(run_dir, tmp_path):
    """Its final gait is the last θ it recorded, on the robot as it was then: the failure at
    6 s, after the stop, never happened."""
    stopped = tmp_path / "stopped"
    shutil.copytree(run_dir, stopped)
    lines = (stopped / "theta.csv").read_text().splitlines(keepends=True)
    (stopped / "theta.csv").write_text("".join(lines[:1] + [line for line in lines[1:] if float(line.split(",")[1]) <= 4.0]))
    summary = json.loads((stopped / "summary.json").read_text())
    kept = (stopped / "theta.csv").read_text().count("\n") - 1
    (stopped / "summary.json").write_text(json.dumps(summary | {"duration_s": 4.0, "status": "interrupted",
                                                                "theta_rows": kept}))
    replay = replay_of(stopped, None, seconds=1.0)
    assert replay.gait.iteration == 1 and replay.failed == ()
    with pytest.raises(RenderError, match=r"--at 7 is after the run's end at 4 s \(it stopped before its 8 s\)"):
        replay_of(stopped, 7.0, seconds=1.0)  # a robot with the failure of 6 s, which never happened


def test_a_completed_run_whose_last_reward_was_lost_is_replayed_to_its_end(run_dir, tmp_path):
    """summary.json's duration_s is the last recorded reward's end; a zenoh run whose last
    reward never reached the launcher still ran the robot to its planned end."""
    lost = tmp_path / "lost"
    shutil.copytree(run_dir, lost)
    summary = json.loads((lost / "summary.json").read_text())
    assert summary["status"] == "completed"
    (lost / "summary.json").write_text(json.dumps(summary | {"duration_s": 6.0}))
    assert replay_of(lost, 8.0, seconds=1.0).failed == ("left",)


def test_a_completed_runs_end_is_its_duration_in_whole_windows(run_dir, tmp_path):
    longer = tmp_path / "longer"
    shutil.copytree(run_dir, longer)
    config = json.loads((longer / "config.json").read_text())
    config["run"]["duration_s"] = 9.0  # four 2 s windows: the run ended at 8 s
    (longer / "config.json").write_text(json.dumps(config))
    with pytest.raises(RenderError, match=r"--at 8.5 is after the run's end at 8 s$"):
        replay_of(longer, 8.5, seconds=1.0)


def test_a_clip_is_whole_only_with_its_index_and_every_byte(tmp_path):
    from launch.render import mp4_is_whole

    video = tmp_path / "clip.mp4"
    with imageio.get_writer(video, fps=10, codec="libx264", format="FFMPEG", macro_block_size=8) as writer:
        for shade in range(5):
            writer.append_data(np.full((48, 64, 3), 50 * shade, dtype=np.uint8))
    whole = video.read_bytes()
    assert mp4_is_whole(video)
    for torn in (whole[:len(whole) // 2], whole[:-1], whole + b"\0" * 3):
        video.write_bytes(torn)
        assert not mp4_is_whole(video)


def test_a_clip_ffmpeg_left_unfinished_does_not_replace_the_earlier_one(run_dir, tmp_path, monkeypatch):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"an earlier clip")
    monkeypatch.setattr(launch.render, "mp4_is_whole", lambda path: False)
    with pytest.raises(RenderError, match="ffmpeg left the clip unfinished"):
        launch.render.render_run(run_dir, video, seconds=0.2, fps=10, width=64, height=48)
    assert video.read_bytes() == b"an earlier clip"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]


@pytest.mark.parametrize("failure", [KeyboardInterrupt, OSError])
def test_a_clip_whose_writing_fails_leaves_no_torn_file_and_the_earlier_clip(run_dir, tmp_path, monkeypatch, failure):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"an earlier clip")

    def film_then_fail(world, controllers, n_ticks, renderer, writer, frame_times):
        writer.append_data(np.zeros((48, 64, 3), dtype=np.uint8))
        raise failure("the disk filled up")

    monkeypatch.setattr(launch.render, "film", film_then_fail)
    with pytest.raises(KeyboardInterrupt if failure is KeyboardInterrupt else RenderError):
        launch.render.render_run(run_dir, video, seconds=0.2, fps=10, width=64, height=48)
    assert video.read_bytes() == b"an earlier clip"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]


def test_a_module_without_a_row_of_the_last_iteration_keeps_its_latest_theta(run_dir, tmp_path):
    """The zenoh engine writes no row for a module that died or hung; it is not replayed at 0.5."""
    gappy = tmp_path / "gappy"
    shutil.copytree(run_dir, gappy)
    lines = (gappy / "theta.csv").read_text().splitlines(keepends=True)
    (gappy / "theta.csv").write_text("".join(line for line in lines if not line.startswith("2,8.0,left,")))
    assert len((gappy / "theta.csv").read_text().splitlines()) == len(lines) - 1
    assert gait_at(gappy, None).iteration == 2
    assert gait_at(gappy, None).theta["left"] == gait_at(run_dir, 4.0).theta["left"]


def test_a_module_whose_process_was_down_is_replayed_locked(run_dir, tmp_path):
    """The zenoh engine locks a module whose process died or hung until it sends set-points again."""
    faulty = tmp_path / "faulty"
    shutil.copytree(run_dir, faulty)
    with open(faulty / "events.jsonl", "a") as events:
        for t_s, event in ((1.0, "module_lost"), (2.0, "module_rejoined"), (3.0, "module_unresponsive")):
            events.write(json.dumps({"t_s": t_s, "event": event, "module": "front"}) + "\n")
    assert replay_of(faulty, 1.5, seconds=1.0).failed == ("front",)
    assert replay_of(faulty, 2.5, seconds=1.0).failed == ()
    assert replay_of(faulty, None, seconds=1.0).failed == ("front", "left")
    assert replay_of(faulty, None, seconds=1.0).locked_at == {}, "events without angles: at the initial ones"


def test_a_module_whose_process_died_is_replayed_locked_where_the_run_locked_it(run_dir, tmp_path, monkeypatch):
    """The world locks such a module where it stands (events.jsonl's angles_rad), not at 0 rad;
    a module that --fail had locked already stays at its initial angles."""
    faulty = tmp_path / "faulty"
    shutil.copytree(run_dir, faulty)
    where = [0.3, -0.4, 0.5]
    with open(faulty / "events.jsonl", "a") as events:
        events.write(json.dumps({"t_s": 7.0, "event": "module_lost", "module": "front", "locked_at": "current",
                                 "angles_rad": where}) + "\n")
        events.write(json.dumps({"t_s": 7.5, "event": "module_lost", "module": "left", "locked_at": "initial"}) + "\n")
    replay = replay_of(faulty, None, seconds=1.0)
    assert replay.failed == ("front", "left") and replay.locked_at == {"front": tuple(where)}
    held = {}

    def film_and_measure(world, controllers, n_ticks, renderer, writer, frame_times):
        for _ in range(100):  # 2 s: the servos reach the lock's angles at 2.62 rad/s
            world.step()
        held.update({m: world.joint_angles(m) for m in ("front", "left")})
        raise KeyboardInterrupt

    monkeypatch.setattr(launch.render, "film", film_and_measure)
    with pytest.raises(KeyboardInterrupt):
        launch.render.render_run(faulty, tmp_path / "clip.mp4", seconds=0.2, fps=10, width=64, height=48)
    np.testing.assert_allclose(held["front"], where, atol=0.02)
    np.testing.assert_allclose(held["left"], 0.0, atol=0.02)


def test_settings_the_run_did_not_record_are_named(run_dir, tmp_path, capsys):
    old_run = tmp_path / "old-run"
    shutil.copytree(run_dir, old_run)
    config = json.loads((old_run / "config.json").read_text())
    del config["run"]["world"]["physics"]["contact_dampratio"]  # as a config.json written before it existed
    (old_run / "config.json").write_text(json.dumps(config))
    code, err = roombots_here(capsys, "render", str(old_run), "--out", str(tmp_path / "x.mp4"), "--seconds", "0.1",
                              "--fps", "10", "--width", "160", "--height", "120")
    assert code == 0, err
    assert "has no world.physics.contact_dampratio" in err and "this version's defaults" in err


def test_a_run_that_did_not_record_whole_sections_of_settings_takes_their_defaults(run_dir, tmp_path):
    old_run = tmp_path / "old-run"
    shutil.copytree(run_dir, old_run)
    config = json.loads((old_run / "config.json").read_text())
    del config["run"]["cpg"], config["run"]["world"]["terrain"]
    (old_run / "config.json").write_text(json.dumps(config))
    replay = replay_of(old_run, None, seconds=1.0)
    assert {"cpg", "world.terrain"} <= set(replay.unrecorded)
    assert replay.config.cpg == CpgConfig() and replay.config.world.terrain == Terrain()


def test_a_run_that_did_not_record_its_robot_is_named_as_rebuilt_from_its_file(run_dir, tmp_path):
    old_run = tmp_path / "old-run"
    shutil.copytree(run_dir, old_run)
    config = json.loads((old_run / "config.json").read_text())
    del config["morphology"]  # as a config.json written before runs recorded the robot's document
    (old_run / "config.json").write_text(json.dumps(config))
    replay = replay_of(old_run, None, seconds=1.0)
    assert replay.unrecorded == ("morphology",) and len(replay.morphology.modules) == 5


def test_a_run_of_a_learner_not_installed_here_is_replayed(run_dir, tmp_path):
    """The replay freezes every learner: one of another package (an entry point of
    roombots.learners that this host lacks) made render refuse the run."""
    other = tmp_path / "other-learner"
    shutil.copytree(run_dir, other)
    config = json.loads((other / "config.json").read_text())
    config["run"]["learner"] = "hillclimb"
    (other / "config.json").write_text(json.dumps(config))
    replay = replay_of(other, None, seconds=1.0)
    assert replay.config.learner == "frozen" and replay.gait.theta == replay_of(run_dir, None, seconds=1.0).gait.theta


def test_a_gait_that_diverges_as_its_run_did_is_refused_with_one_line(run_dir, tmp_path, capsys):
    """Oscillators that diverge (a run of --cpg gamma=1000 ends so): the replay ended in a
    traceback."""
    diverging = tmp_path / "diverging"
    shutil.copytree(run_dir, diverging)
    config = json.loads((diverging / "config.json").read_text())
    config["run"]["cpg"]["gamma"] = 1000.0
    (diverging / "config.json").write_text(json.dumps(config))
    out = tmp_path / "x.mp4"
    code, err = roombots_here(capsys, "render", str(diverging), "--out", str(out), "--seconds", "1", "--fps", "10",
                              "--width", "160", "--height", "120")
    assert code == 2 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith(f"roombots render: error: {diverging}: its gait cannot be replayed: "
                                                   "module ")
    assert "oscillators diverged" in err and not out.exists()


def test_a_directory_without_a_run_is_refused(tmp_path, capsys):
    code, err = roombots_here(capsys, "render", str(tmp_path), "--out", str(tmp_path / "x.mp4"))
    assert code == 2 and "is not a run directory" in err


@pytest.mark.parametrize("out, problem", [
    ("clip", "--out must name an .mp4 file"),
    ("clip.png", "--out must name an .mp4 file"),
    ("a-file/clip.mp4", "--out's directory {tmp_path}/a-file is a file, not a directory"),
    ("folder.mp4", "--out {tmp_path}/folder.mp4 is a directory: name an .mp4 file"),
])
def test_an_out_that_cannot_be_a_clip_is_refused_before_anything_is_rendered(run_dir, tmp_path, capsys, out, problem):
    (tmp_path / "a-file").write_text("")
    (tmp_path / "folder.mp4").mkdir()
    code, err = roombots_here(capsys, "render", str(run_dir), "--out", str(tmp_path / out))
    assert code == 2 and problem.format(tmp_path=tmp_path) in err.strip().splitlines()[-1]


@pytest.mark.parametrize("size", [("641", "480"), ("640", "1")])
def test_a_frame_size_the_video_would_change_is_refused(run_dir, tmp_path, capsys, size):
    """ffmpeg resized 641×480 to 648×480 (and 640×1 to 640×8) with a warning of its own."""
    code, err = roombots_here(capsys, "render", str(run_dir), "--out", str(tmp_path / "x.mp4"),
                              "--width", size[0], "--height", size[1])
    assert code == 2 and err.strip().splitlines()[-1] == (
        f"roombots render: error: --width and --height must be multiples of 8 (the video's macro block), "
        f"got {size[0]}×{size[1]}")
    assert not (tmp_path / "x.mp4").exists()


def test_a_frame_rate_whose_frames_miss_the_control_ticks_is_refused(run_dir, tmp_path, capsys):
    """At 30 fps frames would be 40, 40 and 20 ms of robot time apart, shown evenly."""
    code, err = roombots_here(capsys, "render", str(run_dir), "--out", str(tmp_path / "clips" / "x.mp4"), "--fps", "30")
    assert code == 2 and err.strip().splitlines()[-1].endswith(
        "--fps 30: frames must fall on the control ticks, 50 a second; use one of 50, 25, 10, 5, 2, 1")
    assert not (tmp_path / "clips").exists()


def test_a_clip_too_long_to_replay_is_refused_with_one_line(run_dir, tmp_path, capsys):
    code, err = roombots_here(capsys, "render", str(run_dir), "--out", str(tmp_path / "clips" / "x.mp4"),
                              "--seconds", "1e7")
    assert code == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].endswith("--seconds 1e+07: too long to replay (duration_s must be at most "
                                                  "2e+06 s (1e+08 control ticks), got 1e+07)")
    assert not (tmp_path / "clips").exists()


def test_a_clip_ffmpeg_cannot_write_ends_with_one_line(run_dir, capsys):
    code, err = roombots_here(capsys, "render", str(run_dir), "--out", "/proc/clip.mp4", "--seconds", "0.1",
                              "--fps", "10", "--width", "64", "--height", "48")
    assert code == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].endswith("/proc/clip.mp4 cannot be written: No such file or directory")


def test_a_strip_that_cannot_be_written_leaves_the_clip_and_says_so(run_dir, tmp_path, capsys):
    video = tmp_path / "clip.mp4"
    video.with_suffix(".png").mkdir()  # where the strip cannot go
    code, err = roombots_here(capsys, "render", str(run_dir), "--out", str(video), "--seconds", "0.2",
                              "--fps", "10", "--width", "64", "--height", "48")
    assert code == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].endswith(f"{tmp_path}/clip.png cannot be written: Is a directory; "
                                                 f"the clip is in {video}")
    assert len(imageio.mimread(video)) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4", "clip.png"], "no partial file is left"


@pytest.mark.parametrize("theta_csv, problem", [(None, "No such file or directory"),
                                                ("iteration,t_s,module\n1,x,spine\n", "could not convert")])
def test_a_run_without_a_readable_theta_csv_is_named(run_dir, tmp_path, capsys, theta_csv, problem):
    broken = tmp_path / "broken"
    broken.mkdir()
    shutil.copy(run_dir / "config.json", broken)
    if theta_csv is not None:
        (broken / "theta.csv").write_text(theta_csv)
    code, err = roombots_here(capsys, "render", str(broken), "--out", str(tmp_path / "clips" / "x.mp4"))
    assert code == 2 and f"{broken / 'theta.csv'} cannot be read: {problem}" in err
    assert not (tmp_path / "clips").exists(), "a refused render makes no directory"


@pytest.mark.parametrize("value", ["nan", "1e308", "-0.5"])
def test_a_run_whose_theta_csv_holds_a_theta_out_of_range_is_named(run_dir, tmp_path, capsys, value):
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    lines = (broken / "theta.csv").read_text().splitlines(keepends=True)
    last = lines[-1].split(",")
    lines[-1] = ",".join([*last[:3], value, *last[4:]])  # the first parameter of the last row's module
    (broken / "theta.csv").write_text("".join(lines))
    code, err = roombots_here(capsys, "render", str(broken), "--out", str(tmp_path / "clips" / "x.mp4"))
    assert code == 2 and "Traceback" not in err
    assert f"{broken}: its θ of module {last[2]} must be 9 numbers in [0, 1], so it cannot be replayed" in err
    assert not (tmp_path / "clips").exists(), "a refused render makes no directory"


def test_a_run_with_settings_this_version_refuses_is_named(run_dir, tmp_path, capsys):
    old_run = tmp_path / "old-run"
    shutil.copytree(run_dir, old_run)
    config = json.loads((old_run / "config.json").read_text())
    config["run"]["world"]["terrain"]["amplitude_m"] = 5.0  # accepted before steep terrains were refused
    (old_run / "config.json").write_text(json.dumps(config))
    code, err = roombots_here(capsys, "render", str(old_run), "--out", str(tmp_path / "x.mp4"))
    assert code == 2 and "holds settings this version cannot run: amplitude_m 5 makes slopes" in err
    config["run"]["world"]["terrain"]["amplitude_m"] = 0.0
    config["run"]["world"]["physics"]["module_mass_kg"] = 1e-12  # a number MuJoCo refuses, edited in by hand
    (old_run / "config.json").write_text(json.dumps(config))
    code, err = roombots_here(capsys, "render", str(old_run), "--out", str(tmp_path / "x.mp4"))
    assert code == 2 and "Traceback" not in err
    assert "holds settings this version cannot run: Error: error 'inertia must have positive eigenvalues'" in err
    config["run"] = []  # damaged by hand
    (old_run / "config.json").write_text(json.dumps(config))
    code, err = roombots_here(capsys, "render", str(old_run), "--out", str(tmp_path / "x.mp4"))
    assert code == 2 and "holds settings this version cannot run" in err


def test_a_run_is_replayed_on_the_robot_it_recorded_though_its_file_changed(tmp_path, capsys):
    from world_sim.morphology import load_morphology

    robot = tmp_path / "mine.json"
    recorded = load_morphology("type1").to_dict() | {"name": "mine"}
    robot.write_text(json.dumps(recorded))
    out = tmp_path / "run"
    code, err = roombots_here(capsys, "run", "--engine", "inproc", "--robot", str(robot), "--duration", "5",
                              "--out", str(out), "--no-progress")
    assert code == 0, err
    robot.write_text(json.dumps(recorded | {"connections": recorded["connections"][:2], "modules": recorded["modules"][:3]}))
    assert replay_of(out, None, 1.0).morphology.to_dict() == recorded
    robot.unlink()
    assert replay_of(out, None, 1.0).morphology.to_dict() == recorded


@pytest.mark.parametrize("rows_kept", [0, 1])
def test_a_final_gait_that_theta_csv_lost_is_refused_not_replaced_by_an_earlier_one(run_dir, tmp_path, capsys,
                                                                                   rows_kept):
    """Its last rows gone, the replay was of an earlier θ (or θ = 0.5 everywhere), titled as the run's."""
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    lines = (broken / "theta.csv").read_text().splitlines(keepends=True)
    (broken / "theta.csv").write_text("".join(lines[:1 + rows_kept]))
    code, err = roombots_here(capsys, "render", str(broken), "--out", str(tmp_path / "x.mp4"))
    assert code == 2 and err.strip().splitlines()[-1].endswith(
        f"{broken}: theta.csv holds {rows_kept} whole rows, where its summary.json counts {len(lines) - 1}, so its "
        "last gait may not be there; --at SECONDS replays an earlier one")
    assert replay_of(broken, 0.0, 1.0).gait.iteration == 0


def test_an_older_runs_final_gait_that_theta_csv_lost_whole_is_refused(run_dir, tmp_path, capsys):
    """A summary written before theta_rows was counted: no rows, where it counts iterations."""
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    summary = json.loads((broken / "summary.json").read_text())
    del summary["theta_rows"]
    (broken / "summary.json").write_text(json.dumps(summary))
    (broken / "theta.csv").write_text((broken / "theta.csv").read_text().splitlines(keepends=True)[0])
    with pytest.raises(RenderError, match="theta.csv holds no rows, where its summary.json counts 2 iterations"):
        replay_of(broken, None, 1.0)


def test_a_run_going_on_is_replayed_from_its_rows_not_judged_by_the_summary_it_replaces(run_dir, tmp_path):
    """A sweep's rerun writes into the trial's directory, whose summary.json is the last run's
    until the rerun ends."""
    from launch.config import WINDOWS_PER_ITERATION
    from launch.recorder import RunRecorder

    rerun = tmp_path / "rerun"
    shutil.copytree(run_dir, rerun)
    recorded = json.loads((rerun / "config.json").read_text())
    recorder = RunRecorder(rerun, recorded, WINDOWS_PER_ITERATION, 2.0)  # the CSVs start again, summary.json stays
    try:
        assert replay_of(rerun, None, 1.0).gait.iteration == 0
    finally:
        recorder.close()


def test_a_theta_of_a_module_the_robot_never_had_is_refused(run_dir, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    lines = (broken / "theta.csv").read_text().splitlines(keepends=True)
    last = lines[-1].split(",")
    (broken / "theta.csv").write_text("".join([*lines[:-1], ",".join([*last[:2], "tail", *last[3:]])]))
    code, err = roombots_here(capsys, "render", str(broken), "--out", str(tmp_path / "x.mp4"))
    assert code == 2 and err.strip().splitlines()[-1].endswith(
        f"{broken / 'theta.csv'} holds θ of tail, which the run's robot never had")
