"""A run's learning curve (learning.png) drawn from its files, also while it is unfinished."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from launch import figures
from launch.recorder import RunRecorder
from launch.run_stats import moving_average

PNG = b"\x89PNG\r\n\x1a\n"


def recorded_run(tmp_path, rewards_m_s, events=(), close=True):
    recorder = RunRecorder(tmp_path, {"run": {"robot": "type1", "learner": "spsa", "seed": 3}},
                           windows_per_iteration=2, measured_s=2.5)
    for window, reward in enumerate(rewards_m_s):
        recorder.reward(window, 2.5 * (window + 1), reward, "plus" if window % 2 == 0 else "minus")
    for t_s, event, fields in events:
        recorder.event(t_s, event, **fields)
    if close:
        recorder.close(status="completed")
    return tmp_path


@pytest.fixture
def drawn(monkeypatch):
    """The figure plot_run draws, kept open for inspection (and still saved)."""
    figs = []

    def keep(plt, fig, path):
        figs.append(fig)
        fig.savefig(path)

    monkeypatch.setattr(figures, "_save", keep)
    yield figs
    import matplotlib.pyplot as plt

    for fig in figs:
        plt.close(fig)


def lines_by_label(fig) -> dict:
    return {line.get_label(): line for line in fig.axes[0].get_lines()}


def test_the_curve_shows_every_window_the_iterations_the_best_and_the_events(tmp_path, drawn):
    rewards = np.linspace(0.01, 0.2, 24)
    rewards[5] = 0.5  # a fall's fast window
    run_dir = recorded_run(tmp_path, rewards, [(31.0, "module_failed", {"module": "left", "locked_at": "initial"}),
                                               (13.9, "turned_over", {"up_z": -0.95}),
                                               (20.0, "module_lost", {"module": "front", "locked_at": "current"}),
                                               (25.0, "module_rejoined", {"module": "front"})])
    path = figures.plot_run(run_dir)
    assert path == run_dir / "learning.png" and path.read_bytes()[:8] == PNG
    (fig,) = drawn
    lines = lines_by_label(fig)
    np.testing.assert_allclose(lines["window"].get_ydata(), rewards * 100)
    per_iteration = rewards.reshape(-1, 2).mean(axis=1)
    np.testing.assert_allclose(lines[f"per iteration, mean of {figures.SMOOTHING_ITERATIONS}"].get_ydata(),
                               moving_average(per_iteration, figures.SMOOTHING_ITERATIONS) * 100)
    np.testing.assert_allclose(lines["best window so far"].get_ydata(), np.maximum.accumulate(rewards) * 100)
    np.testing.assert_allclose(lines["left fails"].get_xdata(), [31.0, 31.0])
    np.testing.assert_allclose(lines["front process lost"].get_xdata(), [20.0, 20.0])
    np.testing.assert_allclose(lines["front rejoined"].get_xdata(), [25.0, 25.0])
    np.testing.assert_allclose(lines["turned over"].get_xdata(), [13.9])
    title = fig.axes[0].get_title()
    online = json.loads((run_dir / "summary.json").read_text())["online_velocity_cm_s"]
    assert title == f"type1, spsa, seed 3: online {online:.1f} cm/s (completed)"


def test_a_module_that_hangs_again_and_again_gets_a_line_each_time_and_one_legend_entry(tmp_path, drawn):
    """Its 300 lost and rejoined events had 600 legend entries, which covered the curve."""
    events = [(1.0 + i + back_s, kind, {"module": "front"}) for i in range(300)
              for kind, back_s in (("module_lost", 0.0), ("module_rejoined", 0.5))]
    figures.plot_run(recorded_run(tmp_path, np.full(8, 0.1), events))
    (fig,) = drawn
    ax = fig.axes[0]
    _, labels = ax.get_legend_handles_labels()
    assert labels.count("front process lost") == 1 and labels.count("front rejoined") == 1
    assert sum(1 for line in ax.get_lines() if line.get_linestyle() == ":") == 600


def test_a_run_s_lines_being_written_as_it_is_drawn_wait_for_the_next_drawing(tmp_path, drawn):
    """`plot` during a run: the half of a row written so far read as a row (a reward of 0.01
    for 0.0123) or as no JSON at all (the plot refused)."""
    run_dir = recorded_run(tmp_path, [0.01, 0.02, 0.03], [(4.0, "module_lost", {"module": "front"})], close=False)
    with open(run_dir / "rewards.csv", "a") as rewards:
        rewards.write("3,10.0,0.01")
    with open(run_dir / "events.jsonl", "a") as events:
        events.write('{"t_s": 9.0, "event": "module_fa')
    figures.plot_run(run_dir)
    (fig,) = drawn
    np.testing.assert_allclose(lines_by_label(fig)["window"].get_ydata(), [1.0, 2.0, 3.0])
    assert "front process lost" in lines_by_label(fig)


def test_a_finished_run_s_last_line_without_its_newline_is_read_all_the_same(tmp_path):
    """Only a run still going writes a line as it is read: a finished run's last event, its
    newline lost to an editor, must still count (report's falls, render's lost modules)."""
    from launch.run_stats import read_events

    run_dir = recorded_run(tmp_path, [0.01, 0.02], [(4.0, "turned_over", {"up_z": -0.9})])
    events = run_dir / "events.jsonl"
    events.write_text(events.read_text().rstrip("\n"))
    assert read_events(run_dir)[-1]["event"] == "turned_over"
    assert read_events(run_dir, growing=True) == read_events(run_dir)[:-1]


def test_lines_of_events_at_one_time_take_turns_in_dashes_so_that_none_hides_another(tmp_path, drawn):
    """A failure and an attachment at 5 s: the failure's red line covered the attachment's green."""
    figures.plot_run(recorded_run(tmp_path, np.full(8, 0.1), [
        (5.0, "module_failed", {"module": "right", "locked_at": "initial"}),
        (5.0, "module_attached", {"module": "extra", "tick": 250, "neighbours": {}}),
        (10.0, "module_lost", {"module": "front", "locked_at": "current"})]))
    (fig,) = drawn
    lines = lines_by_label(fig)
    dash = figures.SHARED_DASH
    assert lines["right fails"]._unscaled_dash_pattern == (0.0, (dash, dash))
    assert lines["extra attached"]._unscaled_dash_pattern == (dash, (dash, dash))  # in the failure's gaps
    assert lines["front process lost"].get_linestyle() == ":"


def test_an_unfinished_run_with_an_odd_window_is_drawn(tmp_path, drawn):
    run_dir = recorded_run(tmp_path, [0.01, 0.02, 0.03], close=False)
    assert figures.plot_run(run_dir).read_bytes()[:8] == PNG
    (fig,) = drawn
    assert len(lines_by_label(fig)["window"].get_ydata()) == 3
    np.testing.assert_allclose(lines_by_label(fig)["best window so far"].get_ydata(), [1.0, 2.0, 3.0])  # the lone last too
    assert fig.axes[0].get_title() == "type1, spsa, seed 3"


def test_the_terrain_bars_are_named_whichever_terrains_have_them(tmp_path, drawn):
    """A partial sweep (stopped, or reported while running) may lack the a = 0.075 m bars;
    the legend then names the others, without matplotlib's warning of an empty legend."""
    import warnings

    from launch import experiments as ex
    from launch.run_stats import Condition

    def reevaluated(learned_on, evaluated_on):
        name = ex.reeval_condition(learned_on, evaluated_on)
        return ("terrain", name), Condition("terrain", name, rows=[{"reeval_cm_s": 5.0, "snr": 3.0}] * 2)

    conditions = dict((reevaluated(0.15, 0.15), reevaluated(0.0, 0.15)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        figures.plot_terrain(tmp_path / "terrain.png", conditions, ex.Scale(1.0, 5.0))
    legend = drawn[0].axes[1].get_legend()
    assert [text.get_text() for text in legend.get_texts()] == ["own gait", "flat-terrain gait"]


def test_a_terrain_with_only_its_own_gait_has_its_bar_on_its_tick_and_every_label_clears_its_error_bar(tmp_path,
                                                                                                      drawn):
    """The flat terrain has no flat-terrain bar beside its own: it stood left of its tick, beside
    an empty slot. The SNR labels stood inside the bars, where a short bar's error bar struck
    them through."""
    from launch import experiments as ex
    from launch.run_stats import Condition

    conditions = {}
    for learned_on, evaluated_on, values in ((0.0, 0.0, (24.0, 20.0, 28.0)), (0.0, 0.15, (13.0, 9.0, 17.0)),
                                             (0.15, 0.15, (3.7, 0.7, 6.7))):
        name = ex.reeval_condition(learned_on, evaluated_on)
        conditions["terrain", name] = Condition("terrain", name, rows=[{"reeval_cm_s": v, "snr": 4.0} for v in values])
    bars = figures.reevaluation_bars(conditions)
    flat, rough = ex.TERRAINS_M.index(0.0), ex.TERRAINS_M.index(0.15)
    assert [(bar.x, bar.label) for bar in bars] == [
        (flat, "own gait"), (rough - figures.REEVALUATION_BAR_WIDTH / 2, "own gait"),
        (rough + figures.REEVALUATION_BAR_WIDTH / 2, "flat-terrain gait")]
    assert [bar.trials for bar in bars] == [3, 3, 3]
    figures.plot_terrain(tmp_path / "terrain.png", conditions, ex.Scale(1.0, 5.0))
    ax = drawn[0].axes[1]
    labels = [text for text in ax.texts if text.get_text().startswith("SNR")]
    assert [label.get_position() for label in labels] == [(bar.x, bar.mean_cm_s + bar.std_cm_s) for bar in bars]
    assert all(label.get_va() == "bottom" for label in labels)
    assert ax.get_title().endswith("n = 3 trials")


def test_the_curves_match_runs_by_time_when_one_misses_an_iteration():
    """Two runs alike but for a window lost in one: its later iterations are not shifted onto
    the other's earlier ones (the mean and spread stay those of identical runs)."""
    from launch.run_stats import Run

    t_end = 2.5 * np.arange(1, 21)
    reward = t_end / 100.0  # rising: a shift would show
    whole = Run("a", {"learner": "frozen"}, t_end, reward, {})
    missing = Run("b", {"learner": "frozen"}, np.delete(t_end, 9), np.delete(reward, 9), {},
                  window=np.delete(np.arange(20), 9))
    t, mean, std = figures._curves([whole, missing], "max", 1)
    np.testing.assert_allclose(t, 5.0 * np.arange(1, 11))  # iteration 5 (windows 8, 9) is missing in one
    assert std[t > 25.0].max() < 1e-9  # after the lost window: the same values at the same times
    np.testing.assert_allclose(mean[t > 25.0], 100 * t[t > 25.0] / 100.0)


def test_a_curve_that_cannot_be_written_whole_leaves_no_torn_file_and_the_earlier_one(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    run_dir = recorded_run(tmp_path, [0.01, 0.02])
    earlier = figures.plot_run(run_dir).read_bytes()

    def disk_full(fig, path, **options):
        Path(path).write_bytes(PNG)  # the start of a file, then no space left
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", disk_full)
    with pytest.raises(OSError, match="No space left"):
        figures.plot_run(run_dir)
    assert (run_dir / figures.RUN_PLOT).read_bytes() == earlier
    assert sorted(p.name for p in run_dir.iterdir() if "partial" in p.name) == []


def test_the_learning_curve_tells_a_plugged_module_from_an_unplugged_one():
    """Both were green dotted lines: "extra attached" and "left detached" looked alike."""
    lines = figures.MODULE_EVENTS
    assert lines["module_attached"][1] != lines["module_detached"][1]
    assert lines["module_failed"][1] not in (lines["module_attached"][1], lines["module_detached"][1])
