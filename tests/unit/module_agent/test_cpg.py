"""The module CPG (paper eqs. 1-3, Tables 1-2): limit cycle, frequency, phase locking,
clock synchronisation, amplitude 0 and the parameter scaling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from module_agent.cpg import MAX_SUBSTEPS, N_PARAMS, CpgConfig, ModuleCpg, MotorParams, unscale

DT = 0.02  # control period (s)
PI = math.pi


def wrap(angle):
    """Angle(s) wrapped to (-π, π]."""
    return np.angle(np.exp(1j * np.asarray(angle)))


def run(cpg: ModuleCpg, seconds: float, neighbours=()) -> None:
    for _ in range(round(seconds / DT)):
        cpg.step(DT, list(neighbours))


def record(cpg: ModuleCpg, seconds: float):
    """Step for `seconds`; return arrays (ticks, 4) of x and y after every step."""
    xs, ys = [], []
    for _ in range(round(seconds / DT)):
        cpg.step(DT, [])
        xs.append(list(cpg.x))
        ys.append(list(cpg.y))
    return np.array(xs), np.array(ys)


def crossing_times(signal: np.ndarray, dt: float) -> np.ndarray:
    """Times of the zero crossings of a sampled signal (linear interpolation)."""
    s0, s1 = signal[:-1], signal[1:]
    idx = np.flatnonzero((s0 < 0) != (s1 < 0))
    frac = s0[idx] / (s0[idx] - s1[idx])
    return (idx + frac) * dt


AMPLITUDES = (0.35 * PI, 0.5 * PI, 0.7 * PI)
PHASES = (0.0, 1.0, -2.0)
OFFSETS = (0.1, -0.3, 0.5)


def test_motor_limit_cycle_amplitude_and_frequency():
    params = MotorParams(AMPLITUDES, PHASES, OFFSETS)
    cpg = ModuleCpg(CpgConfig(), params)
    run(cpg, 10.0)  # transient
    setpoints = []
    for _ in range(round(20.0 / DT)):
        cpg.step(DT, [])
        setpoints.append(cpg.setpoints())
    swing = np.array(setpoints) - np.array(OFFSETS)  # set-point minus offset, (ticks, 3)
    for m, amplitude in enumerate(AMPLITUDES):
        assert swing[:, m].max() == pytest.approx(amplitude, rel=0.01), f"motor {m} peak"
        assert -swing[:, m].min() == pytest.approx(amplitude, rel=0.01), f"motor {m} trough"
        t = crossing_times(swing[:, m], DT)
        assert len(t) >= 30
        frequency = (len(t) - 1) / 2 / (t[-1] - t[0])
        assert frequency == pytest.approx(0.8, rel=0.01), f"motor {m} frequency"


def test_clock_runs_at_configured_frequency_and_radius():
    cfg = CpgConfig(frequency_hz=1.3, clock_radius=0.7)
    cpg = ModuleCpg(cfg, unscale(np.full(N_PARAMS, 0.5)))
    run(cpg, 10.0)
    xs, ys = record(cpg, 20.0)
    assert np.hypot(xs[:, 0], ys[:, 0]) == pytest.approx(0.7, rel=0.01)
    t = crossing_times(xs[:, 0], DT)
    assert (len(t) - 1) / 2 / (t[-1] - t[0]) == pytest.approx(1.3, rel=0.01)


@pytest.mark.parametrize(
    "phases",
    [(0.0, 0.5, -0.5), (1.5, -1.5, 2.5), (-2.9, 3.0, -1.0), (PI, -PI, PI - 1e-3), (-PI + 1e-3, 0.2, -0.2)],
)
def test_motor_locks_to_clock_at_theta_cm(phases):
    params = MotorParams((0.35 * PI, 0.35 * PI, 0.6 * PI), phases, (0.0, 0.2, -0.2))
    cpg = ModuleCpg(CpgConfig(), params, initial_phase_rad=0.4)
    run(cpg, 10.0)
    xs, ys = record(cpg, 5.0)
    clock = np.arctan2(ys[:, 0], xs[:, 0])
    for m, theta_cm in enumerate(phases):
        motor = np.arctan2(ys[:, m + 1], xs[:, m + 1])
        error = wrap(clock - motor - theta_cm)
        assert np.abs(error).max() < 0.05, f"motor {m}: clock − motor deviates from θ_cm={theta_cm} by {error.max()}"


def test_coupled_clocks_synchronise():
    params = unscale(np.full(N_PARAMS, 0.5))
    a = ModuleCpg(CpgConfig(), params, initial_phase_rad=0.0)
    b = ModuleCpg(CpgConfig(), params, initial_phase_rad=2.5)
    free_a = ModuleCpg(CpgConfig(), params, initial_phase_rad=0.0)
    free_b = ModuleCpg(CpgConfig(), params, initial_phase_rad=2.5)

    def phase(cpg):
        x, y = cpg.clock_state
        return math.atan2(y, x)

    assert abs(wrap(phase(a) - phase(b))) > 2.0
    for _ in range(round(20.0 / DT)):
        state_a, state_b = a.clock_state, b.clock_state  # states of the previous tick
        a.step(DT, [state_b])
        b.step(DT, [state_a])
        free_a.step(DT, [])
        free_b.step(DT, [])
    assert abs(wrap(phase(a) - phase(b))) < 0.05
    # Without the coupling they keep their phase difference (the test is not trivially true).
    assert abs(wrap(phase(free_a) - phase(free_b))) > 2.0
    # Synchronised, they keep their radius and run a little slower than ω (4 periods in 5 s):
    # each sees the other's clock of the previous tick, 0.1 rad behind, which pulls it back.
    start = phase(a)
    for _ in range(round(5.0 / DT)):
        state_a, state_b = a.clock_state, b.clock_state
        a.step(DT, [state_b])
        b.step(DT, [state_a])
    frequency_hz = (4 * 2 * math.pi + wrap(phase(a) - start)) / (2 * math.pi * 5.0)
    assert 0.97 * 0.8 < frequency_hz < 0.8
    assert math.hypot(*a.clock_state) == pytest.approx(1.0, rel=0.01)


@pytest.mark.parametrize("phi", [1.0, -0.5])
def test_a_clock_with_a_clock_clock_phase_settles_that_far_behind_its_neighbour(phi):
    """Eq. 3 pulls oscillator i to θ_i = θ_j − φ_ij: with φ_cc = φ on one module and −φ on its
    neighbour (one consistent phase offset), the first clock lags the second by φ. A sign
    slip would make it lead instead, and every robot run with a nonzero φ_cc would differ."""
    params = unscale(np.full(N_PARAMS, 0.5))
    a = ModuleCpg(CpgConfig(phase_clock_clock_rad=phi), params, initial_phase_rad=0.0)
    b = ModuleCpg(CpgConfig(phase_clock_clock_rad=-phi), params, initial_phase_rad=2.0)
    for _ in range(round(20.0 / DT)):
        state_a, state_b = a.clock_state, b.clock_state  # states of the previous tick, as in a robot
        a.step(DT, [state_b])
        b.step(DT, [state_a])
    phase_a, phase_b = (math.atan2(y, x) for x, y in (a.clock_state, b.clock_state))
    assert wrap(phase_a - phase_b) == pytest.approx(-phi, abs=0.02)


@pytest.mark.parametrize("substeps", [2, 7])
def test_more_substeps_per_period_integrate_the_same_oscillators(substeps):
    """substeps refines the integrator's step within one control period; it must not change
    the period each step covers (at 0.8 Hz the trajectory is the one of a single RK4 step)."""
    params = unscale(np.array([0.5, 0.3, 0.9, 0.6, 0.7, 0.1, 0.4, 0.5, 0.8]))
    coarse = ModuleCpg(CpgConfig(), params, initial_phase_rad=0.3)
    fine = ModuleCpg(CpgConfig(substeps=substeps), params, initial_phase_rad=0.3)
    for _ in range(round(20.0 / DT)):
        coarse.step(DT, [(0.5, 0.5)])
        fine.step(DT, [(0.5, 0.5)])
        np.testing.assert_allclose(fine.state, coarse.state, atol=1e-3)


def test_amplitude_zero_is_safe():
    offsets = (0.3, -0.2, 0.0)
    params = MotorParams((0.0, 0.0, 0.0), (0.5, -3.0, PI), offsets)
    cpg = ModuleCpg(CpgConfig(), params)
    for _ in range(round(30.0 / DT)):
        cpg.step(DT, [(0.3, -0.9)])
        sp = np.array(cpg.setpoints())
        assert np.all(np.isfinite(sp)) and np.all(np.isfinite(cpg.x + cpg.y))
        assert np.abs(sp - offsets).max() <= 1.1e-3

    # Motors exactly at the origin (r = 0, the 1/r of eq. 3) and even a clock at the origin.
    cpg.restore({"x": [0.0, 0.0, 0.0, 0.0], "y": [0.0, 0.0, 0.0, 0.0]})
    for _ in range(50):
        cpg.step(DT, [(0.0, 0.0), (1.0, 0.0)])
    assert np.all(np.isfinite(cpg.x + cpg.y))
    assert np.abs(np.array(cpg.setpoints()) - offsets).max() < 1e-6


def test_amplitude_switch_carries_state_over():
    """set_params keeps the state: no jump in the set-point at a parameter switch."""
    cpg = ModuleCpg(CpgConfig(), MotorParams(AMPLITUDES, PHASES, (0.0, 0.0, 0.0)))
    run(cpg, 5.0)
    before = cpg.setpoints()
    cpg.set_params(MotorParams((0.5, 0.5, 0.5), (2.0, 2.0, 2.0), (0.0, 0.0, 0.0)))
    assert cpg.setpoints() == before
    run(cpg, 20.0)  # and the new parameters take over from there (at the rate 2γμ = 0.5/s)
    radii = [math.hypot(x, y) for x, y in zip(cpg.x[1:], cpg.y[1:])]
    assert radii == pytest.approx([0.5] * 3, rel=0.01)


def test_unscale_midpoint_is_table2_initial_values():
    p = unscale(np.full(N_PARAMS, 0.5))
    assert p.amplitude_rad == pytest.approx((0.35 * PI,) * 3, abs=1e-12)
    assert p.phase_rad == pytest.approx((0.0,) * 3, abs=1e-12)
    assert p.offset_rad == pytest.approx((0.0,) * 3, abs=1e-12)


def test_unscale_range_ends():
    low, high = unscale(np.zeros(N_PARAMS)), unscale(np.ones(N_PARAMS))
    assert low.amplitude_rad == pytest.approx((0.0,) * 3, abs=1e-12)
    assert high.amplitude_rad == pytest.approx((0.7 * PI,) * 3)
    assert low.phase_rad == pytest.approx((-PI,) * 3)
    assert high.phase_rad == pytest.approx((PI,) * 3)
    assert low.offset_rad == pytest.approx((-0.2 * PI,) * 3)
    assert high.offset_rad == pytest.approx((0.2 * PI,) * 3)


def test_unscale_layout_is_per_motor_amplitude_phase_offset():
    theta = np.array([0.0, 0.5, 1.0, 1.0, 0.0, 0.5, 0.5, 1.0, 0.0])
    p = unscale(theta)
    assert p.amplitude_rad == pytest.approx((0.0, 0.7 * PI, 0.35 * PI), abs=1e-12)
    assert p.phase_rad == pytest.approx((0.0, -PI, PI), abs=1e-12)
    assert p.offset_rad == pytest.approx((0.2 * PI, 0.0, -0.2 * PI), abs=1e-12)


@pytest.mark.parametrize("shape", [(8,), (10,), (9, 1), (3, 3), ()])
def test_unscale_rejects_wrong_shape(shape):
    with pytest.raises(ValueError):
        unscale(np.full(shape, 0.5))


@pytest.mark.parametrize(
    "kwargs", [{"frequency_hz": 0.0}, {"gamma": -1.0}, {"clock_radius": 0.0}, {"w_clock_motor": -0.1}, {"substeps": 0},
               {"substeps": MAX_SUBSTEPS + 1}, {"clock_radius": 1e200}, {"frequency_hz": 1e308}]  # μ = 1e400 or ω = 6e308 overflow
)
def test_cpg_config_rejects_bad_values(kwargs):
    [name] = kwargs
    with pytest.raises(ValueError, match=f"^{name} must"):
        CpgConfig(**kwargs)


def test_cpg_config_takes_up_to_max_substeps():
    """The documented bound (1 to 1000 RK4 steps per period) is inclusive: --cpg substeps=1000 runs."""
    assert MAX_SUBSTEPS == 1000
    assert CpgConfig(substeps=MAX_SUBSTEPS).substeps == 1000


def test_cpg_config_defaults_are_table_1():
    """A run without --cpg runs the paper's oscillators (Table 1a; README, "Reading the paper
    as a specification"): 0.8 Hz, γ = 1, clock-clock coupling 5 at φ = 0, clock→motor 5,
    motor→clock 1.5; and this project's choices, a clock of radius 1 and one RK4 step per
    control period."""
    assert CpgConfig() == CpgConfig(frequency_hz=0.8, gamma=1.0, clock_radius=1.0, w_clock_clock=5.0,
                                    w_clock_motor=5.0, w_motor_clock=1.5, phase_clock_clock_rad=0.0, substeps=1)
