"""The module's central pattern generator: four coupled Hopf oscillators (paper §3.1–3.2).

Oscillator 0 is the clock, oscillators 1–3 drive the module's three servos. Each
oscillator follows eqs. 1–3 in Cartesian form:

    ẋ = γ(μ − r²)x − ω̄y,   ẏ = γ(μ − r²)y + ω̄x,
    ω̄ = ω + Σ_j (w_ij / r_i)[(x_i y_j − x_j y_i) cos φ_ij − (x_i x_j + y_i y_j) sin φ_ij]

With x = r cos θ the coupling term equals w_ij r_j sin(θ_j − θ_i − φ_ij), so oscillator i
settles at θ_i = θ_j − φ_ij. μ is the square of the limit-cycle radius, and the radius
is the motor's amplitude parameter (Table 2), so the servo set-point x + offset swings
±amplitude radians about the offset.

The integrator uses only +, −, ×, / and sqrt, in a fixed order, so that every process
that runs the same oscillators gets the same bits. It is compiled with Numba (a tenth of
the pure-Python time; no fast-math, so no reordering or fused multiply-adds): the compiled
kernel gives the bits of its own Python source run on Python floats (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from bus.validate import non_negative, positive, require

MOTOR_START_RADIUS = 1e-3
"""Radius a motor oscillator starts at, relative to the clock's, off the unstable origin."""
GAIT_BUILD_UP_S = 30.0
"""Seconds for a gait to build up from rest: a motor oscillator grows from MOTOR_START_RADIUS at
the rate γμ (1/s, μ = amplitude² in rad²), so a 0.5 rad swing takes about 25 s, Table 2's
initial 0.35π about 7 s."""

N_MOTORS = 3
N_PARAMS = 3 * N_MOTORS
"""Open parameters per module: (amplitude, phase, offset) for each of the three motors."""

AMPLITUDE_RANGE_RAD = (0.0, 0.7 * math.pi)
PHASE_RANGE_RAD = (-math.pi, math.pi)
OFFSET_RANGE_RAD = (-0.2 * math.pi, 0.2 * math.pi)
PARAM_RANGES_RAD = (AMPLITUDE_RANGE_RAD, PHASE_RANGE_RAD, OFFSET_RANGE_RAD)
"""Table 2 ranges, in the order the nine parameters are laid out for each motor."""

R_MIN = 1e-9
"""Radius below which 1/r of eq. 3 is taken at this value (amplitude 0 is legal)."""


MAX_SUBSTEPS = 1000
"""The most RK4 steps per control period CpgConfig takes."""


@dataclass(frozen=True)
class CpgConfig:
    """Fixed oscillator parameters (Table 1) and the integrator's step.

    frequency_hz: ω/2π of every oscillator. gamma: amplitude contraction γ (1/(s·rad²)).
    clock_radius: limit-cycle radius of the clock oscillator (dimensionless).
    w_*: coupling strengths (1/s). substeps: RK4 steps per control period, at most
    MAX_SUBSTEPS (a 20 µs step in a 20 ms period: far finer than the oscillators need).
    """

    frequency_hz: float = 0.8
    gamma: float = 1.0
    clock_radius: float = 1.0
    w_clock_clock: float = 5.0
    w_clock_motor: float = 5.0
    w_motor_clock: float = 1.5
    phase_clock_clock_rad: float = 0.0
    substeps: int = 1

    def __post_init__(self) -> None:
        require(self, ("frequency_hz", "gamma", "clock_radius"), positive, "> 0")
        require(self, ("w_clock_clock", "w_clock_motor", "w_motor_clock"), non_negative, ">= 0")
        require(self, ("phase_clock_clock_rad",), math.isfinite, "finite")
        require(self, ("frequency_hz",), lambda f: math.isfinite(2.0 * math.pi * f),
                "small enough that ω = 2π·f is finite")
        require(self, ("clock_radius",), lambda r: math.isfinite(r * r), "small enough that μ = radius² is finite")
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= MAX_SUBSTEPS):
            raise ValueError(f"substeps must be an integer in [1, {MAX_SUBSTEPS}], got {self.substeps}")


@dataclass(frozen=True)
class MotorParams:
    """Open parameters of the three motors in radians (Table 2)."""

    amplitude_rad: tuple[float, float, float]
    phase_rad: tuple[float, float, float]
    offset_rad: tuple[float, float, float]


def unscale(theta: np.ndarray) -> MotorParams:
    """Map nine scaled parameters in [0, 1] (per motor: amplitude, phase, offset) to radians."""
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (N_PARAMS,):
        raise ValueError(f"theta must have shape ({N_PARAMS},), got {theta.shape}")
    columns = []
    for kind, (low, high) in enumerate(PARAM_RANGES_RAD):
        columns.append(tuple(float(low + (high - low) * theta[3 * m + kind]) for m in range(N_MOTORS)))
    return MotorParams(*columns)


# Signatures given, so that Numba compiles (or loads from its cache) at import time: a module
# process is then ready before its first tick, which the world's step deadline covers.
@numba.njit("void(float64[:], float64[:], float64[:, :], float64[:, :], float64[:])", cache=True)
def _derivatives(s, consts, motor_terms, neighbours, out):
    """Write (ẋ_0..ẋ_3, ẏ_0..ẏ_3) at state s = (x_0..x_3, y_0..y_3) into out (see ``ModuleCpg``)."""
    gamma, omega, w_cc, w_mc, w_cm = consts[0], consts[1], consts[2], consts[3], consts[4]
    cos_cc, sin_cc, mu_c = consts[5], consts[6], consts[7]
    xc, yc = s[0], s[N_MOTORS + 1]
    rc = math.sqrt(xc * xc + yc * yc)
    rc = rc if rc > R_MIN else R_MIN
    coupling_c = 0.0
    for j in range(neighbours.shape[0]):
        xn, yn = neighbours[j, 0], neighbours[j, 1]
        coupling_c += w_cc * ((xc * yn - xn * yc) * cos_cc - (xc * xn + yc * yn) * sin_cc)
    for m in range(N_MOTORS):
        xm, ym = s[1 + m], s[N_MOTORS + 2 + m]
        mu_m, cos_mc, sin_mc = motor_terms[m, 0], motor_terms[m, 1], motor_terms[m, 2]
        cos_cm, sin_cm = motor_terms[m, 3], motor_terms[m, 4]
        coupling_c += w_mc * ((xc * ym - xm * yc) * cos_mc - (xc * xm + yc * ym) * sin_mc)
        rm = math.sqrt(xm * xm + ym * ym)
        rm = rm if rm > R_MIN else R_MIN
        w_bar = omega + w_cm * ((xm * yc - xc * ym) * cos_cm - (xm * xc + ym * yc) * sin_cm) / rm
        radial = gamma * (mu_m - (xm * xm + ym * ym))
        out[1 + m] = radial * xm - w_bar * ym
        out[N_MOTORS + 2 + m] = radial * ym + w_bar * xm
    w_bar_c = omega + coupling_c / rc
    radial_c = gamma * (mu_c - (xc * xc + yc * yc))
    out[0] = radial_c * xc - w_bar_c * yc
    out[N_MOTORS + 1] = radial_c * yc + w_bar_c * xc


@numba.njit("void(float64[:], float64[:], float64[:, :], float64[:, :], float64, int64)", cache=True)
def rk4_steps(s, consts, motor_terms, neighbours, h, substeps):
    """Advance state s in place by ``substeps`` RK4 steps of h seconds, neighbours held fixed."""
    half_h, sixth_h = 0.5 * h, h / 6.0
    n = s.shape[0]
    k1, k2, k3, k4, stage = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for _ in range(substeps):
        _derivatives(s, consts, motor_terms, neighbours, k1)
        for i in range(n):
            stage[i] = s[i] + half_h * k1[i]
        _derivatives(stage, consts, motor_terms, neighbours, k2)
        for i in range(n):
            stage[i] = s[i] + half_h * k2[i]
        _derivatives(stage, consts, motor_terms, neighbours, k3)
        for i in range(n):
            stage[i] = s[i] + h * k3[i]
        _derivatives(stage, consts, motor_terms, neighbours, k4)
        for i in range(n):
            s[i] = s[i] + sixth_h * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


class ModuleCpg:
    """The four oscillators of one module, integrated one control period at a time.

    State: x[i], y[i] for i = 0 (clock), 1..3 (motors), kept as one array
    (x_0..x_3, y_0..y_3). Neighbour clocks are held constant over a period (they
    arrive once per control tick).
    """

    def __init__(self, config: CpgConfig, params: MotorParams, initial_phase_rad: float = 0.0):
        self.config = config
        self.omega = 2.0 * math.pi * config.frequency_hz
        xc = config.clock_radius * math.cos(initial_phase_rad)
        yc = config.clock_radius * math.sin(initial_phase_rad)
        # Motors start a little off the origin so that they are not stuck on the
        # unstable equilibrium; the clock coupling pulls them to their phase at once.
        self.state = np.array([xc] + [MOTOR_START_RADIUS * xc] * N_MOTORS + [yc] + [MOTOR_START_RADIUS * yc] * N_MOTORS)
        self.set_params(params)

    @property
    def x(self) -> list[float]:
        return self.state[:N_MOTORS + 1].tolist()

    @property
    def y(self) -> list[float]:
        return self.state[N_MOTORS + 1:].tolist()

    def set_params(self, params: MotorParams) -> None:
        """Switch to new open parameters. The oscillators' state carries over, so each x moves
        on smoothly towards its new amplitude and phase; a new offset shifts its set-point at
        once (by up to 0.4π for random search), which the servos' speed limit then spreads."""
        cfg = self.config
        self.params = params
        self.mu = [cfg.clock_radius**2] + [a * a for a in params.amplitude_rad]
        # Per motor: μ, then cos/sin of φ for motor -> clock (2π − θ_cm) and clock -> motor (θ_cm).
        self._motor_terms = np.array([
            (mu, math.cos(2.0 * math.pi - p), math.sin(2.0 * math.pi - p), math.cos(p), math.sin(p))
            for mu, p in zip(self.mu[1:], params.phase_rad)])
        phi = cfg.phase_clock_clock_rad
        self._consts = np.array([cfg.gamma, self.omega, cfg.w_clock_clock, cfg.w_motor_clock, cfg.w_clock_motor,
                                 math.cos(phi), math.sin(phi), self.mu[0]])

    @property
    def clock_state(self) -> tuple[float, float]:
        """Clock oscillator (x, y), the only state shared with neighbours."""
        return float(self.state[0]), float(self.state[N_MOTORS + 1])

    def setpoints(self) -> tuple[float, float, float]:
        """Servo set-points x_m + offset_m, radians."""
        x, off = self.state, self.params.offset_rad
        return (float(x[1]) + off[0], float(x[2]) + off[1], float(x[3]) + off[2])

    def step(self, dt_s: float, neighbour_clocks: list[tuple[float, float]]) -> None:
        """Advance all four oscillators by dt_s seconds (RK4), neighbours held fixed."""
        neighbours = np.array(neighbour_clocks, dtype=float).reshape(-1, 2)
        rk4_steps(self.state, self._consts, self._motor_terms, neighbours,
                  dt_s / self.config.substeps, self.config.substeps)

    def snapshot(self) -> dict:
        """Oscillator state as plain floats (for checkpoints)."""
        return {"x": self.x, "y": self.y}

    def restore(self, snapshot: dict) -> None:
        self.state = np.array([float(v) for v in snapshot["x"]] + [float(v) for v in snapshot["y"]])
