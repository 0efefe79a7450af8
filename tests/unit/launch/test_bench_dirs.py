"""`roombots bench` keeps every run it makes inside its --out, whatever --robots names, sets
earlier runs there aside as `roombots run` does, and ends with one line, not a traceback, when
it is stopped or cannot write a run."""

from __future__ import annotations

from pathlib import Path

import pytest

from launch import bench
from launch.cli import run_dir_name
from launch.recorder import RunRecorder
from tests.in_process_cli import roombots_here


@pytest.mark.parametrize("robot, name", [("type1", "type1"), ("chain:5", "chain_5"), ("legged:2", "legged_2"),
                                         ("/home/someone/robots/bot.json", "bot"), ("../bot.json", "bot")])
def test_a_robots_run_directories_are_named_after_its_file_or_generator_alone(robot, name):
    from launch.cli import build_parser, config_from_args, default_out_dir

    assert run_dir_name(robot) == name
    if not robot.endswith(".json"):  # a generator or shipped robot: also run's default --out
        config, _ = config_from_args(build_parser().parse_args(["run", "--robot", robot, "--seed", "4"]))
        assert default_out_dir(config).name.startswith(f"{name}-spsa-s4-")


BENCH = ["bench", "--robots", "type1", "--duration", "5", "--trace-duration", "5"]


@pytest.fixture
def runs_made(monkeypatch):
    """bench's runs, recorded instead of run: (engine, out dir) each."""
    made = []

    def fake_run(config, morphology, out_dir, show_progress, options):
        made.append((config.engine, Path(out_dir)))
        RunRecorder(out_dir, {"run": {}}, windows_per_iteration=2, measured_s=2.5).close()
        return {"realtime_factor": 1.0, "tick_p50_ms": 1.0, "tick_p99_ms": 1.0, "duration_s": 5.0}

    monkeypatch.setattr(bench, "execute_run", fake_run)
    monkeypatch.setattr(bench, "summarize", lambda trace: [])
    return made


def test_a_bench_over_an_earlier_one_sets_its_runs_aside(runs_made, tmp_path, capsys):
    assert roombots_here(capsys, *BENCH, "--out", str(tmp_path))[0] == 0
    code, err = roombots_here(capsys, *BENCH, "--out", str(tmp_path))
    assert code == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 6 and sum(name.startswith("type1-inproc") for name in names) == 2, names
    [earlier] = [name for name in names if name.startswith("type1-inproc-")]
    assert f"{tmp_path / 'type1-inproc'} held an earlier run; it is now in {tmp_path / earlier}" in err


def test_a_bench_whose_run_is_still_being_written_stops_with_one_line(runs_made, tmp_path, capsys):
    going = RunRecorder(tmp_path / "type1-inproc", {"run": {}}, windows_per_iteration=2, measured_s=2.5)
    try:
        code, err = roombots_here(capsys, *BENCH, "--out", str(tmp_path))
    finally:
        going.close()
    assert code == 1 and runs_made == [] and "Traceback" not in err
    assert err.strip().splitlines()[-1] == (f"error: --out {tmp_path / 'type1-inproc'} holds a run that is still going; "
                                            f"the runs so far are in {tmp_path}")


def test_a_bench_stopped_by_ctrl_c_says_where_its_runs_are(runs_made, monkeypatch, tmp_path, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, "execute_run", interrupted)
    code, err = roombots_here(capsys, *BENCH, "--out", str(tmp_path))
    assert code == 130 and err.strip().splitlines()[-1] == f"interrupted; the runs so far are in {tmp_path}"


def test_a_bench_stopped_mid_way_prints_the_rows_it_measured(runs_made, monkeypatch, tmp_path, capsys):
    measured = bench.execute_run

    def interrupted_at_chain_2(config, *args, **kwargs):
        if config.robot == "chain:2":
            raise KeyboardInterrupt
        return measured(config, *args, **kwargs)

    monkeypatch.setattr(bench, "execute_run", interrupted_at_chain_2)
    from launch.cli import main

    assert main(["bench", "--robots", "type1", "chain:2", "--duration", "5", "--trace-duration", "5",
                 "--out", str(tmp_path)]) == 130
    out, err = capsys.readouterr()
    assert [line.split()[:2] for line in out.splitlines()] == [["robot", "engine"], ["type1", "inproc"],
                                                               ["type1", "zenoh"]]
    assert err.strip().splitlines()[-1] == f"interrupted; the runs so far are in {tmp_path}"


def test_a_bench_of_robot_files_and_generators_writes_only_inside_its_out_dir(runs_made, tmp_path, capsys):
    robot = tmp_path / "elsewhere" / "bot.json"
    robot.parent.mkdir()
    robot.write_text((Path(__file__).parents[3] / "world_sim" / "morphologies" / "type1.json").read_text())
    out = tmp_path / "bench"
    code, err = roombots_here(capsys, "bench", "--robots", str(robot), "chain:5", "--duration", "5",
                              "--trace-duration", "5", "--out", str(out))
    assert code == 0, err
    assert sorted(path.name for _, path in runs_made) == sorted(
        ["bot-inproc", "bot-zenoh", "bot-zenoh-traced", "chain_5-inproc", "chain_5-zenoh", "chain_5-zenoh-traced"])
    assert {path.parent for _, path in runs_made} == {out}


def test_a_scaling_bench_prints_a_row_per_chain(runs_made, tmp_path, capsys):
    from launch.cli import main

    assert main(["bench", "--scaling", "--duration", "5", "--trace-duration", "5", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:2] == ["modules", "RTF"]
    assert [int(line.split()[0]) for line in lines[1:]] == list(bench.SCALING_CHAINS)


def test_robots_given_to_a_scaling_bench_are_refused_not_ignored(runs_made, tmp_path, capsys):
    code, err = roombots_here(capsys, "bench", "--scaling", "--robots", "type2", "--out", str(tmp_path))
    assert code == 2 and runs_made == []
    assert err.strip().splitlines()[-1].endswith("--robots is not used with --scaling, which measures chains of its own")


def test_a_bench_runs_each_robot_with_roombots_runs_defaults(runs_made, monkeypatch, tmp_path, capsys):
    """Type 2's perturbation c is 0.05 in `roombots run`; a bench of it at Type 1's 0.025 would
    measure another run than the one it names."""
    configs = []
    record = bench.execute_run

    def noting_the_config(config, *args, **kwargs):
        configs.append(config)
        return record(config, *args, **kwargs)

    monkeypatch.setattr(bench, "execute_run", noting_the_config)
    code, err = roombots_here(capsys, "bench", "--robots", "type2", "--duration", "5", "--trace-duration", "5",
                              "--out", str(tmp_path))
    assert code == 0, err
    assert len(configs) == 3 and {config.spsa.perturbation_c for config in configs} == {0.05}


def test_a_bench_whose_run_another_takes_after_the_check_stops_with_one_line(runs_made, monkeypatch, tmp_path, capsys):
    """Another run may take the directory between prepare_out_dir's look and the run's start."""
    from launch.recorder import OutDirBusy

    def taken(config, morphology, out_dir, show_progress, options):
        raise OutDirBusy(f"{out_dir} is being written by another run")

    monkeypatch.setattr(bench, "execute_run", taken)
    code, err = roombots_here(capsys, *BENCH, "--out", str(tmp_path))
    assert code == 1 and "Traceback" not in err
    assert err.strip().splitlines()[-1] == (f"error: {tmp_path / 'type1-inproc'} is being written by another run; "
                                            f"the runs so far are in {tmp_path}")


def test_a_run_without_its_tick_timing_is_shown_as_such_not_a_traceback(runs_made, monkeypatch, tmp_path):
    """A zenoh run whose world's timing event was lost has no tick_p50_ms nor tick_p99_ms."""
    measured = bench.execute_run

    def untimed(config, *args, **kwargs):
        summary = measured(config, *args, **kwargs)
        return {k: v for k, v in summary.items() if not k.startswith("tick_")} if config.engine == "zenoh" else summary

    monkeypatch.setattr(bench, "execute_run", untimed)
    rows = []
    bench.run_bench(["type1"], 5.0, 5.0, tmp_path, rows)
    assert [row[-2:] for row in rows] == [("1.000", "1.000"), ("n/a", "n/a")]


def test_a_trace_that_cannot_be_read_stops_the_bench_with_one_line(runs_made, monkeypatch, tmp_path, capsys):
    from bus.trace import TraceError

    def unreadable(trace):
        raise TraceError(f"cannot read trace {trace}: it is empty")

    monkeypatch.setattr(bench, "summarize", unreadable)
    code, err = roombots_here(capsys, *BENCH, "--out", str(tmp_path))
    assert code == 1 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(f"error: cannot read trace {tmp_path / 'type1-zenoh-traced'}")
