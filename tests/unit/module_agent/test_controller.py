"""ModuleController: windows, freezing, set-points; and the controller settings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from module_agent.controller import CHECKPOINT_KEYS, LearnerFailed, ModuleController
from module_agent.cpg import N_PARAMS, CpgConfig, ModuleCpg, unscale
from module_agent.learners import FrozenLearner, RandomSearchLearner, SpsaConfig, SpsaLearner
from module_agent.settings import ControllerSettings, build_controller, module_rng, sharing_a_stream

TICKS = 5
DT = 0.02
START = np.array([0.5, 0.3, 0.9, 0.6, 0.7, 0.1, 0.4, 0.5, 0.8])  # offsets far from 0


def reward_for(window: int) -> float:
    return 0.05 + 0.01 * ((window * 7) % 5)


def test_freeze_at_window_and_setpoints_are_x_plus_offset():
    controller = ModuleController(
        "m", [], CpgConfig(), SpsaLearner(START, np.random.default_rng(1), SpsaConfig()),
        ticks_per_window=TICKS, control_period_s=DT, freeze_at_window=4,
    )
    twin = SpsaLearner(START, np.random.default_rng(1), SpsaConfig())  # the same learner, by hand
    kinds, estimates = [], []
    for tick in range(10 * TICKS):
        boundary = tick % TICKS == 0
        reward = reward_for(tick // TICKS - 1) if boundary and tick > 0 else None
        x_before = list(controller.cpg.x)
        out = controller.on_tick(tick, {}, reward)
        window = controller.last_window
        if boundary:
            assert window.window == tick // TICKS
            kinds.append(window.kind)
            estimates.append(window.theta_estimate.copy())
            if window.window < 4:
                if tick > 0:
                    twin.observe(reward)
                expected_run, expected_kind = twin.window_params()
                assert window.kind == expected_kind
                np.testing.assert_array_equal(window.theta_run, expected_run)
        offsets = unscale(window.theta_run).offset_rad
        expected = tuple(x_before[m + 1] + offsets[m] for m in range(3))
        assert out.setpoints_rad == expected
        assert out.clock == controller.cpg.clock_state

    assert kinds == ["plus", "minus", "plus", "minus"] + ["frozen"] * 6
    assert isinstance(controller.learner, FrozenLearner)
    # Frozen at θ after the two completed iterations (the reward of window 3 was used).
    twin.observe(reward_for(3))
    assert twin.iteration == 2
    for estimate in estimates[4:]:
        np.testing.assert_array_equal(estimate, twin.theta)
    assert not np.array_equal(twin.theta, START)
    np.testing.assert_array_equal(controller.last_window.theta_run, twin.theta)


def test_setpoints_follow_cpg_with_offset():
    """The controller's set-points equal a bare ModuleCpg's x + offset, tick by tick."""
    learner = FrozenLearner(START, np.random.default_rng(0))
    controller = ModuleController("m", ["z", "b"], CpgConfig(), learner, TICKS, DT)
    reference = ModuleCpg(CpgConfig(), unscale(START))
    neighbours = {"b": (0.6, -0.8), "z": (-1.0, 0.0), "not-a-neighbour": (0.0, 1.0)}
    offsets = unscale(START).offset_rad
    for tick in range(200):
        out = controller.on_tick(tick, neighbours, None)
        expected = tuple(reference.x[m + 1] + offsets[m] for m in range(3))
        assert out.setpoints_rad == pytest.approx(expected, abs=1e-12)
        reference.step(DT, [neighbours["b"], neighbours["z"]])
    assert max(abs(s) for s in out.setpoints_rad) > 0.5  # it does oscillate


def test_missing_reward_means_no_update():
    learner = SpsaLearner(START, np.random.default_rng(2), SpsaConfig())
    controller = ModuleController("m", [], CpgConfig(), learner, TICKS, DT)
    for tick in range(6 * TICKS):
        controller.on_tick(tick, {}, None)
    assert learner.iteration == 0
    assert controller.last_window.window == 5 and controller.last_window.kind == "minus"  # pairs follow the windows
    np.testing.assert_array_equal(learner.theta, START)


def test_finish_completes_last_iteration():
    learner = SpsaLearner(START, np.random.default_rng(2), SpsaConfig())
    controller = ModuleController("m", [], CpgConfig(), learner, TICKS, DT)
    for tick in range(2 * TICKS):
        controller.on_tick(tick, {}, 0.2 if tick == TICKS else None)
    controller.finish(2 * TICKS, 0.1)
    assert learner.iteration == 1
    assert not np.array_equal(learner.theta, START)


def test_a_window_joined_late_is_not_learnt_from():
    """A module that missed a window's first ticks ran other set-points through part of what
    the reward measured: neither the next window start nor ``finish`` learns from it."""
    spsa = SpsaLearner(START, np.random.default_rng(2), SpsaConfig())
    controller = ModuleController("m", [], CpgConfig(), spsa, TICKS, DT)
    for tick in range(2, 2 * TICKS + 1):  # the plus window joined at its third tick
        controller.on_tick(tick, {}, {TICKS: 0.2, 2 * TICKS: 0.1}.get(tick))
    assert spsa.iteration == 0
    np.testing.assert_array_equal(spsa.theta, START)

    random = RandomSearchLearner(START, np.random.default_rng(2))
    controller = ModuleController("m", [], CpgConfig(), random, TICKS, DT)
    for tick in [*range(TICKS), TICKS + 2]:  # the last window joined at its third tick
        controller.on_tick(tick, {}, 0.2 if tick == TICKS + 2 else None)
    best = random.theta.copy()
    controller.finish(2 * TICKS, 0.9)
    np.testing.assert_array_equal(random.theta, best)


def test_a_window_with_ticks_missed_in_its_middle_is_not_learnt_from():
    """A module that hung for a while (its joints locked by the world meanwhile) and caught up
    before the window's end did not run the gait its reward measures."""
    spsa = SpsaLearner(START, np.random.default_rng(2), SpsaConfig())
    controller = ModuleController("m", [], CpgConfig(), spsa, TICKS, DT)
    for tick in [0, 1, 4, *range(TICKS, 2 * TICKS)]:  # ticks 2 and 3 of the plus window missed
        controller.on_tick(tick, {}, 0.2 if tick == TICKS else None)
    controller.finish(2 * TICKS, 0.1)
    assert spsa.iteration == 0
    np.testing.assert_array_equal(spsa.theta, START)


def test_a_window_with_its_last_ticks_missed_is_not_learnt_from():
    """A module that caught up straight to the next window's first tick, or to the run's end,
    missed the end of the window that the reward measures."""
    spsa = SpsaLearner(START, np.random.default_rng(2), SpsaConfig())
    controller = ModuleController("m", [], CpgConfig(), spsa, TICKS, DT)
    for tick in [*range(TICKS - 3), *range(TICKS, 2 * TICKS)]:  # the plus window's last 3 ticks missed
        controller.on_tick(tick, {}, 0.2 if tick == TICKS else None)
    controller.finish(2 * TICKS, 0.1)
    assert spsa.iteration == 0
    np.testing.assert_array_equal(spsa.theta, START)

    random = RandomSearchLearner(START, np.random.default_rng(2))
    controller = ModuleController("m", [], CpgConfig(), random, TICKS, DT)
    for tick in range(2 * TICKS - 2):  # the last window's last 2 ticks missed
        controller.on_tick(tick, {}, None)
    best = random.theta.copy()
    controller.finish(2 * TICKS, 0.9)
    np.testing.assert_array_equal(random.theta, best)


def test_missed_ticks_leave_the_oscillators_where_robot_time_has_them():
    """Alone (no neighbours), a module that missed ticks holds the very state of one that ran
    them all; a gait whose module ran behind in realtime would otherwise slow down."""
    def run(ticks):
        controller = ModuleController("m", [], CpgConfig(), FrozenLearner(START, np.random.default_rng(0)), TICKS, DT)
        return [controller.on_tick(tick, {}) for tick in ticks][-1]

    every_tick = run(range(41))
    assert run([t for t in range(41) if t % 4 != 3]) == every_tick
    assert run([0, 1, 2, 40]) != every_tick, "at most a window of ticks is caught up"


def test_a_window_run_whole_is_learnt_from_though_the_next_windows_first_tick_was_missed():
    """The reward comes with the first tick the module runs of the next window."""
    spsa = SpsaLearner(START, np.random.default_rng(2), SpsaConfig())
    controller = ModuleController("m", [], CpgConfig(), spsa, TICKS, DT)
    for tick in [*range(TICKS), TICKS + 1]:  # the plus window whole, the minus window's first tick missed
        controller.on_tick(tick, {}, 0.2 if tick == TICKS + 1 else None)
    assert spsa.reward_plus == 0.2


def test_missed_ticks_of_a_new_window_run_its_parameters():
    """Random search runs fresh parameters each window: a module that caught up across a
    window's start runs the new window's from there, as one that missed nothing did."""
    def run(ticks):
        controller = ModuleController("m", [], CpgConfig(), RandomSearchLearner(START, np.random.default_rng(0)),
                                      TICKS, DT)
        outputs = [controller.on_tick(tick, {}) for tick in ticks]
        return outputs[-1], controller.window, controller.last_window.theta_run.tolist()

    every_tick = run(range(TICKS + 3))
    assert run([*range(TICKS - 2), TICKS + 2]) == every_tick  # ticks TICKS - 2 to TICKS + 1 missed


def test_a_tick_that_does_not_move_forwards_is_refused():
    controller = ModuleController("m", [], CpgConfig(), FrozenLearner(START, np.random.default_rng(0)), TICKS, DT)
    controller.on_tick(0, {})
    controller.on_tick(1, {})
    with pytest.raises(ValueError, match="tick 1 after tick 1"):
        controller.on_tick(1, {})


def test_controller_rejects_empty_window():
    with pytest.raises(ValueError):
        ModuleController("m", [], CpgConfig(), FrozenLearner(START, np.random.default_rng(0)), 0, DT)


def test_module_rng_depends_on_seed_and_id_only():
    a1 = module_rng(7, "spine").random(5)
    a2 = module_rng(7, "spine").random(5)
    b = module_rng(7, "front").random(5)
    c = module_rng(8, "spine").random(5)
    np.testing.assert_array_equal(a1, a2)
    assert not np.array_equal(a1, b)
    assert not np.array_equal(a1, c)


def test_ids_whose_random_streams_would_be_one_are_found():
    """The streams are keyed by the ids' CRC-32: "plumless" and "buckeroo" share one."""
    assert module_rng(0, "plumless").random() == module_rng(0, "buckeroo").random()
    assert sharing_a_stream(["spine", "buckeroo", "front", "plumless"]) == ("buckeroo", "plumless")
    assert sharing_a_stream(["spine", "front", "hind", "left", "right"]) is None


def test_settings_round_trip_and_build_controller():
    settings = ControllerSettings(
        learner="spsa", seed=3, ticks_per_window=100, control_period_s=0.02,
        cpg=CpgConfig(frequency_hz=0.9), spsa=SpsaConfig(perturbation_c=0.05), freeze_at_window=7,
    )
    assert ControllerSettings.from_dict(settings.to_dict()) == settings
    controller = build_controller("left", ["spine"], settings)
    assert isinstance(controller.learner, SpsaLearner)
    assert controller.learner.config.perturbation_c == 0.05
    assert controller.cpg.config.frequency_hz == 0.9
    assert controller.freeze_at_window == 7
    np.testing.assert_array_equal(controller.learner.theta, np.full(N_PARAMS, 0.5))
    # The module's perturbations come from its own stream.
    twin = SpsaLearner(np.full(N_PARAMS, 0.5), module_rng(3, "left"), SpsaConfig())
    np.testing.assert_array_equal(controller.learner.delta, twin.delta)


def reward_at(tick: int) -> float | None:
    return 0.01 * tick if tick % 10 == 0 else None


@pytest.mark.parametrize("learner", ["spsa", "random", "frozen"])
def test_a_restarted_module_goes_on_from_its_checkpoint_but_not_from_the_window_it_missed_part_of(learner):
    """module_agent writes a checkpoint at the first tick of an even window; a process that
    restarts from it comes back later in that window (here 5 ticks), so it learns as a module
    would that ran every tick but got no reward for that window."""
    settings = ControllerSettings(learner, 1, 10, 0.02)
    original, twin = build_controller("m", [], settings), build_controller("m", [], settings)
    for tick in range(41):
        original.on_tick(tick, {}, reward_at(tick))
    assert sorted(original.checkpoint()) == sorted(CHECKPOINT_KEYS)  # what module_agent --resume checks for
    resumed = build_controller("m", [], settings)
    resumed.restore(json.loads(json.dumps(original.checkpoint())), settings.spsa)
    assert resumed.cpg.snapshot() == original.cpg.snapshot()
    for tick in range(200):
        twin.on_tick(tick, {}, None if tick == 50 else reward_at(tick))
        if tick >= 46:
            resumed.on_tick(tick, {}, reward_at(tick))
    assert resumed.learner.iteration == twin.learner.iteration
    assert resumed.learner.theta.tolist() == twin.learner.theta.tolist()


@pytest.mark.parametrize("learner", ["spsa", "random", "frozen"])
def test_a_controller_restored_from_a_checkpoint_gives_that_checkpoint_again(learner):
    settings = ControllerSettings(learner, 1, 10, 0.02)
    original = build_controller("m", [], settings)
    for tick in range(41):
        original.on_tick(tick, {}, reward_at(tick))
    checkpoint = json.loads(json.dumps(original.checkpoint()))
    resumed = build_controller("m", [], settings)
    resumed.restore(checkpoint, settings.spsa)
    assert json.loads(json.dumps(resumed.checkpoint())) == checkpoint


def test_a_checkpoint_written_after_missed_ticks_resumes_the_oscillators_at_robot_time():
    """A module that missed the first ticks of an even window checkpoints at the first tick it
    ran; resumed from it, its oscillators must run on from that tick, not from the window's
    first (which would put its gait ticks ahead of the robot's time)."""
    settings = ControllerSettings("spsa", 1, 10, 0.02)
    original = build_controller("m", [], settings)
    for tick in (*range(20), 23):  # misses ticks 20-22, then checkpoints at 23 (window 2)
        original.on_tick(tick, {}, None)
    resumed = build_controller("m", [], settings)
    resumed.restore(json.loads(json.dumps(original.checkpoint())), settings.spsa)
    original.on_tick(27, {}, None)
    resumed.on_tick(27, {}, None)
    assert resumed.cpg.snapshot() == original.cpg.snapshot()


def test_a_checkpoint_whose_last_tick_is_outside_its_window_is_refused():
    settings = ControllerSettings("spsa", 1, 10, 0.02)
    original = build_controller("m", [], settings)
    for tick in range(21):
        original.on_tick(tick, {}, None)
    checkpoint = json.loads(json.dumps(original.checkpoint())) | {"last_tick": 35}
    with pytest.raises(ValueError, match="its last tick 35 is not in its window 2 of 10 ticks"):
        build_controller("m", [], settings).restore(checkpoint, settings.spsa)


class Shouting(FrozenLearner):
    def window_params(self):
        return self.theta.copy(), "FROZEN!"


class Unheard(FrozenLearner):
    def window_params(self):
        return self.theta.copy(), "unreported"


class RunningWild(FrozenLearner):
    def window_params(self):
        return self.theta + 2.0, "frozen"


class WanderingOff(FrozenLearner):
    def observe(self, reward_m_s):
        self.theta = self.theta - 1.0


class Tripping(FrozenLearner):
    def observe(self, reward_m_s):
        raise ZeroDivisionError("division by zero")


class Singular(FrozenLearner):
    def observe(self, reward_m_s):
        np.linalg.inv(np.zeros((2, 2)))


class Listed(FrozenLearner):
    def observe(self, reward_m_s):
        self.theta = [0.4] * 9


class Unpaired(FrozenLearner):
    def window_params(self):
        return self.theta.copy()


class Hoarding(FrozenLearner):
    def state(self):
        return {**super().state(), "kept": np.ones(2)}


class Renumbering(FrozenLearner):
    def state(self):
        return {**super().state(), "best_by_window": {3: 0.1}}


class Forgetful(FrozenLearner):
    def state(self):
        raise RuntimeError("nothing kept")


@pytest.mark.parametrize("learner, problem", [
    (Shouting, r"learner 'frozen', window 0: it calls the window 'FROZEN!'; a window kind must match"),
    (Unheard, r"learner 'frozen', window 0: it calls the window 'unreported', rewards.csv's word for a window no "
              r"module reported"),
    (RunningWild, r"learner 'frozen', window 0: the θ it runs must lie in \[0, 1\], got \[2.5, "),
    (WanderingOff, r"learner 'frozen', window 0: its estimate θ after observe must lie in \[0, 1\], got \[-0.5, "),
    (Tripping, r"learner 'frozen' failed in observe \(test_controller.py:\d+\): ZeroDivisionError: division by zero"),
    (Listed, r"learner 'frozen', window 0: its estimate θ after observe is a list, not an array of float64"),
    (Singular, r"learner 'frozen' failed in observe \(test_controller.py:\d+\): LinAlgError: Singular matrix"),
    (Unpaired, r"learner 'frozen', window 0: window_params returned array\(\[0.5, .*not a pair \(θ, kind\)"),
    (Hoarding, r"learner 'frozen', window 0: its state\(\) is no plain JSON, as a checkpoint needs: "
               r"Object of type ndarray is not JSON serializable"),
    (Renumbering, r"learner 'frozen', window 0: its state\(\) is no plain JSON, as a checkpoint needs: read back, "
                  r"it is another \(a tuple for a list, a key that is no string, a NaN\?\)"),
    (Forgetful, r"learner 'frozen' failed in state \(test_controller.py:\d+\): RuntimeError: nothing kept"),
])
def test_a_learner_that_breaks_its_contract_fails_alike_in_any_engine(learner, problem):
    """A window kind that no status message could carry, parameters out of Table 2's ranges (a
    plugin's bug the oscillators would have run), a state no checkpoint can hold, an exception:
    one error naming the learner."""
    controller = ModuleController("m", [], CpgConfig(), learner(START, np.random.default_rng(0)), TICKS, DT)
    with pytest.raises(LearnerFailed, match=problem):
        for tick in range(TICKS + 1):
            controller.on_tick(tick, {}, 0.1 if tick == TICKS else None)


@pytest.mark.parametrize("freeze_at_window", [None, 1])
def test_the_estimate_of_the_last_window_is_checked_also_where_the_learner_is_frozen_next(freeze_at_window):
    """The run's end delivers the last reward with finish(), and --freeze-on-fail froze the
    learner before the next window's check: neither checked what observe left."""
    controller = ModuleController("m", [], CpgConfig(), WanderingOff(START, np.random.default_rng(0)), TICKS, DT,
                                  freeze_at_window=freeze_at_window)
    for tick in range(TICKS):
        controller.on_tick(tick, {}, None)
    with pytest.raises(LearnerFailed, match=r"learner 'frozen', window 0: its estimate θ after observe must lie"):
        if freeze_at_window is None:
            controller.finish(TICKS, 0.1)
        else:
            controller.on_tick(TICKS, {}, 0.1)


def a_checkpoint(learner) -> dict:
    """A checkpoint as a module writes it to disk (JSON), after a few ticks."""
    controller = ModuleController("m", [], CpgConfig(), learner, TICKS, DT)
    for tick in range(2 * TICKS + 1):
        controller.on_tick(tick, {}, 0.1 if tick == TICKS else None)
    return json.loads(json.dumps(controller.checkpoint()))


@pytest.mark.parametrize("field, value, problem", [
    (("window",), -1, "window must be an integer >= 0"),
    (("last_tick",), 2.5, "last_tick must be an integer >= 0"),
    (("kind",), "Plus!", "kind must match"),
    (("theta_run",), [0.5] * 8, "theta_run must be 9 numbers in [0, 1]"),
    (("theta_run",), [5.0] * 9, "theta_run must be 9 numbers in [0, 1]"),
    (("cpg", "x"), [0.0, 0.0, 0.0], "cpg.x must be 4 finite numbers"),
    (("cpg", "y"), [float("nan")] * 4, "cpg.y must be 4 finite numbers"),
    (("cpg", "y"), [10 ** 400] * 4, "cpg.y must be 4 finite numbers"),
    (("learner", "name"), "genetic", "learner must be a learner state of one of spsa, random, frozen"),
    (("learner", "name"), ["spsa"], "learner must be a learner state of one of spsa, random, frozen"),
    (("learner", "theta"), [float("nan")] * 9, "learner.theta must be 9 numbers in [0, 1]"),
    (("learner", "iteration"), 1.5, "learner.iteration must be an integer >= 0"),
    (("learner", "iteration"), 2 ** 64, "learner.iteration must be below 18446744073709551616"),  # its status
    (("window",), 2 ** 64, "window must be below 18446744073709551616"),
    (("last_tick",), 2 ** 64, "last_tick must be below 18446744073709551616"),
    (("learner", "rng"), {"bit_generator": "MT19937"}, "learner.rng must be the state of a PCG64 random stream"),
    (("learner", "rng", "has_uint32"), 10 ** 400, "learner.rng must be the state of a PCG64 random stream"),
    (("learner", "delta"), [0.5] * 9, "learner.delta must be 9 values of ±1"),
    (("learner", "delta"), [1.0] * 8 + [0.0], "learner.delta must be 9 values of ±1"),  # ĝ would divide by 0
    (("learner", "reward_plus"), float("inf"), "learner.reward_plus must be a finite number or null"),
    (("learner", "kind"), "frozen", "learner.kind must be plus or minus"),
    # A random search's: a best reward of +inf no window could ever beat, a θ to run outside the box.
    (("learner", "best_reward"), float("inf"), "learner.best_reward must be a finite number or -Infinity"),
    (("learner", "current"), [0.5] * 8 + [1.5], "learner.current must be 9 numbers in [0, 1]"),
    (("learner", "current"), [-0.1] + [0.5] * 8, "learner.current must be 9 numbers in [0, 1]"),
])
def test_a_checkpoint_out_of_shape_or_range_is_refused_naming_the_field(field, value, problem):
    """Read back from a file it could hold anything: a cpg state of 3 values would reach the
    compiled kernel, which does not check its bounds; NaN would end the process at its first
    set-points."""
    from module_agent.controller import check_checkpoint

    random_search_field = field[:1] == ("learner",) and field[-1] in ("best_reward", "current")
    learner = (RandomSearchLearner(START, np.random.default_rng(2)) if random_search_field
               else SpsaLearner(START, np.random.default_rng(2), SpsaConfig()))
    checkpoint = a_checkpoint(learner)
    check_checkpoint(checkpoint)
    target = checkpoint
    for key in field[:-1]:
        target = target[key]
    target[field[-1]] = value
    with pytest.raises(ValueError, match=problem.replace("(", r"\(").replace("[", r"\[")):
        check_checkpoint(checkpoint)


@pytest.mark.parametrize("x, y", [([0.0] * 4, [0.0] * 4),  # every oscillator at the Hopf origin, for ever
                                  ([1e200] * 4, [0.0] * 4),  # RK4 would diverge, blaming the settings
                                  ([1.0, 0.1, 0.1, 23.0], [0.0] * 4)])
def test_oscillators_no_run_reaches_are_not_resumed(x, y):
    settings = ControllerSettings("spsa", 1, TICKS, DT)
    checkpoint = a_checkpoint(SpsaLearner(START, np.random.default_rng(2), SpsaConfig())) | {"cpg": {"x": x, "y": y}}
    with pytest.raises(ValueError, match=r"its oscillators' radii .* must be at most 22, the clock's above 0"):
        build_controller("m", [], settings).restore(checkpoint, settings.spsa)


def test_a_checkpoint_of_another_learner_is_refused_and_a_frozen_one_only_after_the_freeze():
    spsa = a_checkpoint(SpsaLearner(START, np.random.default_rng(2), SpsaConfig()))
    frozen = a_checkpoint(FrozenLearner(START, np.random.default_rng(2)))

    def controller(freeze_at_window=None):
        return ModuleController("m", [], CpgConfig(), SpsaLearner(START, np.random.default_rng(0), SpsaConfig()),
                                TICKS, DT, freeze_at_window)

    with pytest.raises(ValueError, match="it holds a frozen learner, where this run's module runs spsa"):
        controller().restore(frozen, SpsaConfig())
    controller(freeze_at_window=2).restore(frozen, SpsaConfig())  # frozen at window 2 by --freeze-on-fail
    with pytest.raises(ValueError, match="it holds a spsa learner, where this run's module runs frozen"):
        controller(freeze_at_window=1).restore(spsa, SpsaConfig())
    controller().restore(spsa, SpsaConfig())
