"""`roombots run` stops at the first Ctrl-C or SIGTERM and ignores later ones until it is done."""

from __future__ import annotations

import os
import signal

import pytest

from launch.cli import stopped_by_the_first_signal


@pytest.mark.parametrize("first, second", [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM, signal.SIGINT),
                                           (signal.SIGINT, signal.SIGTERM)])
def test_the_first_stop_signal_interrupts_and_later_ones_cannot_cut_the_clean_up_short(first, second):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    cleaned_up = False
    with stopped_by_the_first_signal():
        try:
            os.kill(os.getpid(), first)
            raise AssertionError("the first signal must interrupt")
        except KeyboardInterrupt:
            os.kill(os.getpid(), second)
            cleaned_up = True
    assert cleaned_up
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_a_first_stop_signal_while_a_finished_run_closes_its_files_cannot_cut_that_short(tmp_path, capsys, monkeypatch):
    """The run ran every tick: its summary and curve are written, and it is completed."""
    import json

    from launch import recorder
    from launch.cli import main
    from reward_broadcaster.core import RewardConfig

    close = recorder.RunRecorder.close

    def close_after_a_signal(self, *args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return close(self, *args, **kwargs)

    monkeypatch.setattr(recorder.RunRecorder, "close", close_after_a_signal)
    out = tmp_path / "run"
    code = main(["run", "--engine", "inproc", "--no-progress", "--duration", str(2 * RewardConfig.window_s),
                 "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    assert (out / "learning.png").exists()


def test_a_stop_before_the_run_starts_ends_with_one_line(monkeypatch, capsys):
    """A Ctrl-C while the options are resolved (the robot's model is built): no traceback."""
    from launch import cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "config_from_args", interrupted)
    assert cli.main(["run", "--engine", "inproc", "--no-progress"]) == 130
    assert capsys.readouterr().err == "interrupted\n"
