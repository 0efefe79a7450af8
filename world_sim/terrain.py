"""Rough terrain of the paper (§5.2): height(x, y) = a·cos(b·y)·sin(b·x).

The surface is periodic with period 2π/b in x and y, so a height field a few periods wide
is enough: when the robot nears the edge the world shifts it back by whole periods (the
ground under it is then the same) and adds the shift to the displacement the reward sees.
a = 0 is a flat plane and needs no shifting.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from bus.validate import finite_number

GROUND_GEOM = "ground"
"""Name of the terrain's geom (plane or height field) in the robot's model."""


MAX_HEIGHT_FIELD_SIDE = 10_001
"""Samples along a side of the height field: 10⁸ heights, 0.4 GB (a Type 1 field has 401)."""


@dataclass(frozen=True)
class Terrain:
    """amplitude_m: a (m). wavenumber_rad_m: b (rad/m). periods: height-field width in periods.
    samples_per_period: height-field resolution along x and y."""

    amplitude_m: float = 0.0
    wavenumber_rad_m: float = 2.5
    periods: int = 4
    samples_per_period: int = 100

    def __post_init__(self) -> None:
        if not (finite_number(self.amplitude_m) and self.amplitude_m >= 0):
            raise ValueError(f"terrain amplitude_m must be >= 0, got {self.amplitude_m}")
        if not (finite_number(self.wavenumber_rad_m) and self.wavenumber_rad_m > 0):
            raise ValueError(f"wavenumber_rad_m must be > 0, got {self.wavenumber_rad_m}")
        if not (isinstance(self.periods, int) and self.periods >= 2 and self.periods % 2 == 0):
            raise ValueError(f"periods must be an even integer >= 2, got {self.periods}")
        if not (isinstance(self.samples_per_period, int) and self.samples_per_period >= 8):
            raise ValueError(f"samples_per_period must be an integer >= 8, got {self.samples_per_period}")
        if self.periods * self.samples_per_period + 1 > MAX_HEIGHT_FIELD_SIDE:
            raise ValueError(f"periods × samples_per_period must be below {MAX_HEIGHT_FIELD_SIDE} (a height field "
                             f"of at most {MAX_HEIGHT_FIELD_SIDE} samples a side), got {self.periods} × "
                             f"{self.samples_per_period}")

    @property
    def flat(self) -> bool:
        return self.amplitude_m == 0.0

    @property
    def steepest_slope(self) -> float:
        """Largest gradient magnitude of the surface, a·b (rise per run, dimensionless)."""
        return self.amplitude_m * self.wavenumber_rad_m

    @property
    def period_m(self) -> float:
        return 2 * math.pi / self.wavenumber_rad_m

    @property
    def half_width_m(self) -> float:
        return self.periods * self.period_m / 2

    def height(self, x_m, y_m):
        """Terrain height (m) at (x, y), scalars or arrays."""
        b = self.wavenumber_rad_m
        return self.amplitude_m * np.cos(b * np.asarray(y_m)) * np.sin(b * np.asarray(x_m))

    def max_height_near(self, x_m: float, y_m: float, radius_m: float) -> float:
        """Highest terrain point within radius_m of (x, y), sampled on a fine grid (m)."""
        if self.flat:
            return 0.0
        offsets = np.linspace(-radius_m, radius_m, 21)
        gx, gy = np.meshgrid(x_m + offsets, y_m + offsets)
        inside = (gx - x_m) ** 2 + (gy - y_m) ** 2 <= radius_m**2
        return float(self.height(gx[inside], gy[inside]).max())

    def recentre_limit_m(self, reach_m: float) -> float:
        """How far (m, along x or y) a robot's root may go from the origin before it is shifted
        back, so that no part of a robot reaching reach_m from its root leaves the height field."""
        return self.half_width_m - max(self.period_m, reach_m)

    def periods_for(self, reach_m: float) -> int:
        """The fewest periods (even, and at least this terrain's) of a height field on which a
        robot reaching reach_m from its root stays: its root may go a period from the origin."""
        periods = self.periods
        while dataclasses.replace(self, periods=periods).recentre_limit_m(reach_m) < self.period_m:
            periods += 2
        return periods

    def recentre_shift(self, x_m: float, y_m: float, reach_m: float = 0.0) -> tuple[float, float]:
        """Whole-period shift (m) that brings a robot at (x, y), reaching reach_m from there,
        back near the origin, or (0, 0)."""
        if self.flat:
            return 0.0, 0.0
        limit = self.recentre_limit_m(reach_m)
        p = self.period_m
        shift_x = -round(x_m / p) * p if abs(x_m) > limit else 0.0
        shift_y = -round(y_m / p) * p if abs(y_m) > limit else 0.0
        return shift_x, shift_y

    def _grid(self) -> tuple[int, np.ndarray]:
        n = self.periods * self.samples_per_period + 1
        axis = np.linspace(-self.half_width_m, self.half_width_m, n)
        return n, axis

    def asset_xml(self) -> str:
        if self.flat:
            return ""
        n, _ = self._grid()
        w = self.half_width_m
        a = self.amplitude_m
        # MuJoCo height fields are elevations in [0, 1] scaled by 2a and lowered by a.
        return f'<hfield name="terrain" nrow="{n}" ncol="{n}" size="{w} {w} {2 * a} {0.1}"/>'

    def elevation(self) -> np.ndarray:
        """Height-field data, row-major with rows along y, normalised to [0, 1]."""
        _, axis = self._grid()
        gx, gy = np.meshgrid(axis, axis)
        return ((self.height(gx, gy) + self.amplitude_m) / (2 * self.amplitude_m)).ravel()

    def geom_xml(self) -> str:
        if self.flat:
            return f'<geom name="{GROUND_GEOM}" type="plane" size="0 0 0.05" material="grid"/>'
        return f'<geom name="{GROUND_GEOM}" type="hfield" hfield="terrain" pos="0 0 {-self.amplitude_m}" material="grid"/>'
