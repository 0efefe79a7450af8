"""`roombots run` leaves its learning curve; `roombots plot` draws it again, or says why not."""

from __future__ import annotations

from tests.in_process_cli import roombots_here

PNG = b"\x89PNG\r\n\x1a\n"


def test_a_run_leaves_its_learning_curve_and_plot_redraws_it(roombots, tmp_path):
    out = tmp_path / "run"
    done = roombots.run("run", "--engine", "inproc", "--duration", "10", "--fail", "left@5", "--out", str(out),
                        "--no-progress")
    assert done.returncode == 0, done.stderr
    curve = out / "learning.png"
    assert curve.read_bytes()[:8] == PNG
    curve.unlink()
    again = roombots.run("plot", str(out))
    assert again.returncode == 0, again.stderr
    assert again.stdout.strip() == str(curve) and curve.read_bytes()[:8] == PNG
    curve.unlink()
    curve.mkdir()  # where the plot cannot be written
    blocked = roombots.run("plot", str(out))
    assert blocked.returncode == 1 and blocked.stderr.strip() == f"roombots plot: error: {curve}: Is a directory"


def test_a_learning_curve_that_cannot_be_written_is_named_not_its_temporary_file(tmp_path, capsys, monkeypatch):
    """In a read-only folder the error named .learning.<id>.partial.png, which the user never asked for."""
    import errno

    from launch import figures

    run = tmp_path / "run"
    assert roombots_here(capsys, "run", "--engine", "inproc", "--duration", "5", "--no-progress", "--out", str(run))[0] == 0

    def read_only(plt, fig, path):
        raise OSError(errno.EROFS, "Read-only file system", str(run / ".learning.2f17.partial.png"))

    monkeypatch.setattr(figures, "_save", read_only)
    code, err = roombots_here(capsys, "plot", str(run))
    assert code == 1 and err.strip() == f"roombots plot: error: {run / 'learning.png'}: Read-only file system"

    def encoder_error(plt, fig, path):  # PIL's own, with no errno: it was "[Errno None] None: ..."
        raise OSError("encoder error -2 when writing image file")

    monkeypatch.setattr(figures, "_save", encoder_error)
    code, err = roombots_here(capsys, "plot", str(run))
    assert code == 1 and err.strip() == (f"roombots plot: error: {run}: learning.png cannot be written: encoder error -2 "
                                         "when writing image file")


def test_plot_names_what_a_directory_lacks(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    code, err = roombots_here(capsys, "plot", str(tmp_path))
    assert code == 2
    assert f"{tmp_path} is not a run directory: no rewards.csv, events.jsonl" in err


def test_plot_names_a_run_directory_that_is_not_there(tmp_path, capsys):
    code, err = roombots_here(capsys, "plot", str(tmp_path / "nosuch"))
    assert code == 2
    assert err.strip().splitlines()[-1] == f"roombots plot: error: {tmp_path / 'nosuch'}: no such directory"


def test_plot_names_a_run_whose_files_it_cannot_read(tmp_path, capsys):
    for name in ("rewards.csv", "events.jsonl"):
        (tmp_path / name).write_text("")
    (tmp_path / "config.json").write_text("{}")  # no "run" settings
    code, err = roombots_here(capsys, "plot", str(tmp_path))
    assert code == 2
    assert err.strip().splitlines()[-1] == (f"roombots plot: error: {tmp_path / 'config.json'} cannot be read "
                                            "(KeyError: 'run')")
    (tmp_path / "config.json").write_text('{"run": {"robot": "type1", "learner": "spsa", "seed": 0}}')
    (tmp_path / "events.jsonl").write_text('{"t_s": 0.0, "event": "run_started"}\n\n{"t_s": 1.0, "ev')  # line 3
    (tmp_path / "summary.json").write_text("{}")  # a run that ended: its files are whole, or damaged
    code, err = roombots_here(capsys, "plot", str(tmp_path))
    assert code == 2
    assert err.strip().splitlines()[-1] == (f"roombots plot: error: {tmp_path / 'events.jsonl'} cannot be read "
                                            "(ValueError: events.jsonl line 3, column 14: Unterminated string starting at)")


def test_plot_names_a_summary_that_is_no_object(tmp_path, capsys):
    """It was a traceback: AttributeError: 'list' object has no attribute 'get'."""
    run = tmp_path / "run"
    assert roombots_here(capsys, "run", "--engine", "inproc", "--duration", "5", "--no-progress", "--out", str(run))[0] == 0
    (run / "summary.json").write_text("[]")
    code, err = roombots_here(capsys, "plot", str(run))
    assert code == 2 and err.strip().splitlines()[-1] == (f"roombots plot: error: {run / 'summary.json'} cannot be read "
                                                          "(TypeError: it holds a list, not an object)")
