"""The module's central pattern generator: four coupled Hopf oscillators (paper §3.1–3.2).

Oscillator 0 is the clock, oscillators 1–3 drive the module's three servos. Each
oscillator follows eqs. 1–3 in Cartesian form:

    ẋ = γ(μ − r²)x − ω̄y,   ẏ = γ(μ − r²)y + ω̄x,
    ω̄ = ω + Σ_j (w_ij / r_i)[(x_i y_j − x_j y_i) cos φ_ij − (x_i x_j + y_i y_j) sin φ_ij]

With x = r cos θ the coupling term equals w_ij r_j sin(θ_j − θ_i − φ_ij), so oscillator i
settles at θ_i = θ_j − φ_ij. μ is the square of the limit-cycle radius, and the radius
is the motor's amplitude parameter (Table 2), so the servo set-point x + offset swings
±amplitude radians about the offset.

The integrator uses only +, −, ×, / and sqrt on Python floats, in a fixed order, so that
every process that runs the same oscillators gets the same bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bus.validate import non_negative, positive, require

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


@dataclass(frozen=True)
class CpgConfig:
    """Fixed oscillator parameters (Table 1) and the integrator's step.

    frequency_hz: ω/2π of every oscillator. gamma: amplitude contraction γ (1/s·rad²).
    clock_radius: limit-cycle radius of the clock oscillator (dimensionless).
    w_*: coupling strengths (1/s). substeps: RK4 steps per control period.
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
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps}")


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


class ModuleCpg:
    """The four oscillators of one module, integrated one control period at a time.

    State: x[i], y[i] for i = 0 (clock), 1..3 (motors). Neighbour clocks are held
    constant over a period (they arrive once per control tick).
    """

    def __init__(self, config: CpgConfig, params: MotorParams, initial_phase_rad: float = 0.0):
        self.config = config
        self.omega = 2.0 * math.pi * config.frequency_hz
        self.x = [config.clock_radius * math.cos(initial_phase_rad)] + [0.0] * N_MOTORS
        self.y = [config.clock_radius * math.sin(initial_phase_rad)] + [0.0] * N_MOTORS
        # Motors start a little off the origin so that they are not stuck on the
        # unstable equilibrium; the clock coupling pulls them to their phase at once.
        for i in range(1, N_MOTORS + 1):
            self.x[i] = 1e-3 * self.x[0]
            self.y[i] = 1e-3 * self.y[0]
        self.set_params(params)

    def set_params(self, params: MotorParams) -> None:
        """Switch to new open parameters; the state carries over (no jump in set-points)."""
        self.params = params
        self.mu = [self.config.clock_radius**2] + [a * a for a in params.amplitude_rad]
        # Per motor: μ, then cos/sin of φ for motor -> clock (2π − θ_cm) and clock -> motor (θ_cm).
        self._motor_terms = tuple(
            (mu, math.cos(2.0 * math.pi - p), math.sin(2.0 * math.pi - p), math.cos(p), math.sin(p))
            for mu, p in zip(self.mu[1:], params.phase_rad))
        phi = self.config.phase_clock_clock_rad
        self._cos_cc, self._sin_cc = math.cos(phi), math.sin(phi)

    @property
    def clock_state(self) -> tuple[float, float]:
        """Clock oscillator (x, y), the only state shared with neighbours."""
        return self.x[0], self.y[0]

    def setpoints(self) -> tuple[float, float, float]:
        """Servo set-points x_m + offset_m, radians."""
        off = self.params.offset_rad
        return (self.x[1] + off[0], self.x[2] + off[1], self.x[3] + off[2])

    def _derivatives(self, x: list[float], y: list[float], neighbours: list[tuple[float, float]]):
        cfg = self.config
        gamma, omega = cfg.gamma, self.omega
        w_cc, w_mc, w_cm = cfg.w_clock_clock, cfg.w_motor_clock, cfg.w_clock_motor
        cos_cc, sin_cc = self._cos_cc, self._sin_cc
        xc, yc = x[0], y[0]
        rc = math.sqrt(xc * xc + yc * yc)
        rc = rc if rc > R_MIN else R_MIN

        coupling_c = 0.0
        for xn, yn in neighbours:
            coupling_c += w_cc * ((xc * yn - xn * yc) * cos_cc - (xc * xn + yc * yn) * sin_cc)
        dx = [0.0]
        dy = [0.0]
        for xm, ym, (mu_m, cos_mc, sin_mc, cos_cm, sin_cm) in zip(x[1:], y[1:], self._motor_terms):
            coupling_c += w_mc * ((xc * ym - xm * yc) * cos_mc - (xc * xm + yc * ym) * sin_mc)
            rm = math.sqrt(xm * xm + ym * ym)
            rm = rm if rm > R_MIN else R_MIN
            w_bar = omega + w_cm * ((xm * yc - xc * ym) * cos_cm - (xm * xc + ym * yc) * sin_cm) / rm
            radial = gamma * (mu_m - (xm * xm + ym * ym))
            dx.append(radial * xm - w_bar * ym)
            dy.append(radial * ym + w_bar * xm)
        w_bar_c = omega + coupling_c / rc
        radial_c = gamma * (self.mu[0] - (xc * xc + yc * yc))
        dx[0] = radial_c * xc - w_bar_c * yc
        dy[0] = radial_c * yc + w_bar_c * xc
        return dx, dy

    def step(self, dt_s: float, neighbour_clocks: list[tuple[float, float]]) -> None:
        """Advance all four oscillators by dt_s seconds (RK4), neighbours held fixed."""
        h = dt_s / self.config.substeps
        half_h, sixth_h = 0.5 * h, h / 6.0  # hoisted: the products below associate the same way
        for _ in range(self.config.substeps):
            x0, y0 = self.x, self.y
            k1x, k1y = self._derivatives(x0, y0, neighbour_clocks)
            k2x, k2y = self._derivatives([a + half_h * k for a, k in zip(x0, k1x)],
                                         [a + half_h * k for a, k in zip(y0, k1y)], neighbour_clocks)
            k3x, k3y = self._derivatives([a + half_h * k for a, k in zip(x0, k2x)],
                                         [a + half_h * k for a, k in zip(y0, k2y)], neighbour_clocks)
            k4x, k4y = self._derivatives([a + h * k for a, k in zip(x0, k3x)],
                                         [a + h * k for a, k in zip(y0, k3y)], neighbour_clocks)
            self.x = [a + sixth_h * (p + 2.0 * q + 2.0 * r + s) for a, p, q, r, s in zip(x0, k1x, k2x, k3x, k4x)]
            self.y = [a + sixth_h * (p + 2.0 * q + 2.0 * r + s) for a, p, q, r, s in zip(y0, k1y, k2y, k3y, k4y)]

    def snapshot(self) -> dict:
        """Oscillator state as plain floats (for checkpoints)."""
        return {"x": list(self.x), "y": list(self.y)}

    def restore(self, snapshot: dict) -> None:
        self.x = [float(v) for v in snapshot["x"]]
        self.y = [float(v) for v in snapshot["y"]]
