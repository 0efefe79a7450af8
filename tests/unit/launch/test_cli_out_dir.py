"""`roombots run --out DIR` into a directory that holds an earlier run keeps that run whole,
under another name, and starts the new one in an empty DIR; a run still going there, a
config.json that no run wrote, a sweep's DIR, or a DIR that cannot be a directory is refused."""

from __future__ import annotations

import json

import pytest

from launch.cli import main
from launch.recorder import RunRecorder
from reward_broadcaster.core import RewardConfig
from tests.in_process_cli import roombots_here

RUN = ["run", "--engine", "inproc", "--no-progress", "--duration", str(2 * RewardConfig.window_s)]


def test_an_earlier_run_in_the_out_dir_is_set_aside_not_overwritten(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main([*RUN, "--seed", "1", "--out", str(out)]) == 0
    (out / "trace.mcap").write_bytes(b"an earlier run's trace")
    first_rewards = (out / "rewards.csv").read_bytes()
    capsys.readouterr()
    assert main([*RUN, "--seed", "2", "--out", str(out)]) == 0
    [earlier] = [path for path in tmp_path.iterdir() if path != out]
    assert earlier.name.startswith("demo-")
    assert f"{out} held an earlier run; it is now in {earlier}" in capsys.readouterr().err
    assert (earlier / "rewards.csv").read_bytes() == first_rewards
    assert (earlier / "trace.mcap").exists() and not (out / "trace.mcap").exists()
    assert (out / "rewards.csv").read_bytes() != first_rewards


def test_the_earlier_run_is_named_by_its_start_not_by_its_files_last_change(tmp_path, capsys):
    """A run copied, or its config.json touched, keeps the time it was run at."""
    import time

    out = tmp_path / "copy"
    assert main([*RUN, "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    started = time.mktime((2026, 1, 2, 3, 4, 5, 0, 0, -1))
    (out / "config.json").write_text(json.dumps({**config, "started_unix_s": started}))  # its mtime: now
    assert main([*RUN, "--out", str(out)]) == 0
    assert (tmp_path / "copy-20260102-030405").is_dir()


def exit_code_and_error(capsys, *args: str) -> tuple[int, str]:
    """Exit code and the last line of stderr, the error itself."""
    code, err = roombots_here(capsys, *args)
    return code, err.strip().splitlines()[-1]


def test_a_run_still_going_in_the_out_dir_is_refused_and_left_alone(tmp_path, capsys):
    out = tmp_path / "busy"
    going = RunRecorder(out, {"run": {}}, windows_per_iteration=2, measured_s=2.5)  # holds config.json locked
    try:
        code, error = exit_code_and_error(capsys, *RUN, "--out", str(out))
        assert code == 2 and error.endswith(f"--out {out} holds a run that is still going")
        assert list(tmp_path.iterdir()) == [out]
    finally:
        going.close()
    assert main([*RUN, "--out", str(out)]) == 0  # once it has ended, it is set aside


def test_a_run_holds_its_out_dir_until_its_learning_curve_is_drawn(tmp_path, capsys, monkeypatch):
    """A second run into the same DIR while the first draws learning.png (a second or two)
    would set the directory aside and take the first run's curve into its own."""
    import launch.figures
    from launch.recorder import run_in_progress

    drawn = []
    real_plot_run = launch.figures.plot_run

    def plot_run(run_dir):
        summary = json.loads((run_dir / "summary.json").read_text())  # the curve's title says how it ended
        drawn.append((run_in_progress(run_dir), summary["status"]))
        return real_plot_run(run_dir)

    monkeypatch.setattr(launch.figures, "plot_run", plot_run)
    out = tmp_path / "demo"
    assert main([*RUN, "--out", str(out)]) == 0
    assert drawn == [(True, "completed")] and (out / "learning.png").exists()
    assert not run_in_progress(out)


@pytest.mark.parametrize("file, text, problem", [
    ("config.json", '{"editor": "vim"}', "holds a config.json that no run wrote"),
    pytest.param("config.json", "[" * 100_000 + "]" * 100_000, "holds a config.json that no run wrote",
                 id="nested-too-deeply"),  # was a traceback
    # A run into a sweep's directory would write its files beside the report; the sweep would
    # then refuse to go on (it holds a run), or the next run would rename the whole sweep away.
    ("experiment.json", '{"duration_scale": 1.0}', "holds a sweep (experiment.json), not a run"),
    # The run would truncate it without a word.
    ("rewards.csv", "precious\n", "holds rewards.csv that no run wrote (it has no config.json)"),
])
def test_a_directory_that_holds_no_run_is_refused_and_left_alone(tmp_path, capsys, file, text, problem):
    project = tmp_path / "project"
    project.mkdir()
    (project / file).write_text(text)
    code, error = exit_code_and_error(capsys, *RUN, "--out", str(project))
    assert code == 2 and error.endswith(f"--out {project} {problem}; give another directory")
    assert list(tmp_path.iterdir()) == [project] and [p.name for p in project.iterdir()] == [file]


def test_an_out_dir_that_cannot_be_a_directory_is_refused(tmp_path, capsys):
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    assert exit_code_and_error(capsys, *RUN, "--out", str(a_file)) == (
        2, f"roombots run: error: --out {a_file} is a file, not a directory")
    code, error = exit_code_and_error(capsys, *RUN, "--out", str(a_file / "run"))
    assert code == 2 and error.endswith("cannot make the directory: Not a directory")
    assert exit_code_and_error(capsys, *RUN, "--out", "/dev/null") == (
        2, "roombots run: error: --out /dev/null is not a directory")


def test_an_earlier_run_in_the_working_directory_is_set_aside(tmp_path, monkeypatch, capsys):
    here = tmp_path / "here"
    assert main([*RUN, "--out", str(here)]) == 0
    monkeypatch.chdir(here)
    assert main([*RUN, "--out", "."]) == 0
    assert (tmp_path / "here" / "summary.json").is_file()
    assert [p.name.startswith("here-") for p in tmp_path.iterdir() if p != here] == [True]


def test_an_earlier_run_that_cannot_be_set_aside_is_refused_and_left_alone(tmp_path, capsys, monkeypatch):
    """A mount point, or a parent directory it may not write: one line, not a traceback."""
    from pathlib import Path

    out = tmp_path / "demo"
    assert main([*RUN, "--out", str(out)]) == 0
    before = sorted(p.name for p in out.iterdir())

    def refuse(self, target):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "rename", refuse)
    code, error = exit_code_and_error(capsys, *RUN, "--out", str(out))
    assert code == 2 and f"--out {out} holds an earlier run that cannot be set aside as {out}-" in error
    assert error.endswith(": Permission denied") and sorted(p.name for p in out.iterdir()) == before


@pytest.fixture
def unwritable_dir(tmp_path):
    """A directory in which no file can be made: one of our own made read-only, or for root
    (whom no mode stops) sysfs's /sys/fs; the test is skipped where neither is to be had."""
    import os
    import tempfile
    from pathlib import Path

    if os.geteuid() != 0:
        folder = tmp_path / "read-only"
        folder.mkdir(mode=0o555)
        yield folder
        folder.chmod(0o755)
        return
    folder = Path("/sys/fs")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        yield folder
        return
    pytest.skip("no directory refuses root a file here")


def test_an_out_dir_that_cannot_be_written_is_refused_before_the_run(unwritable_dir, capsys):
    """Before, the run started and failed at its first file, exit code 1."""
    code, error = exit_code_and_error(capsys, *RUN, "--out", str(unwritable_dir))
    assert code == 2 and error.startswith(f"roombots run: error: --out {unwritable_dir}: cannot write in the directory")


def test_an_earlier_run_in_a_directory_that_takes_no_new_file_is_still_set_aside(tmp_path, monkeypatch):
    """Setting it aside needs only its parent to be writable, and the new run gets a fresh DIR."""
    import tempfile

    from launch.cli import prepare_out_dir

    out = tmp_path / "demo"
    assert main([*RUN, "--out", str(out)]) == 0

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    earlier = prepare_out_dir(out)
    assert earlier is not None and (earlier / "config.json").is_file() and list(out.iterdir()) == []


def test_a_directory_holding_a_secure_runs_credentials_but_no_run_is_refused(tmp_path, capsys):
    """A --secure run would write its new credentials beside the stale ones."""
    stale = tmp_path / "stale"
    (stale / "secure").mkdir(parents=True)
    (stale / "secure" / "module-extra.json5").write_text("{}")
    code, error = exit_code_and_error(capsys, *RUN, "--out", str(stale))
    assert code == 2 and error.endswith(f"--out {stale} holds secure that no run wrote (it has no config.json); "
                                        "give another directory")
