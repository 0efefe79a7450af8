"""RunConfig and the settings it holds refuse values read back from a config.json that no run
could have had, with a ValueError naming the field (render and branch read them back)."""

from __future__ import annotations

import pytest

from launch.config import RunConfig
from world_sim.terrain import Terrain


@pytest.mark.parametrize("duration_s", [0, -1.0, float("inf"), 10 ** 400])
def test_a_duration_that_is_no_positive_finite_number_is_refused(duration_s):
    with pytest.raises(ValueError, match="duration_s must be > 0"):
        RunConfig(duration_s=duration_s)


@pytest.mark.parametrize("amplitude_m", [-0.1, float("nan"), 10 ** 400])
def test_a_terrain_amplitude_that_is_no_finite_number_at_least_0_is_refused(amplitude_m):
    with pytest.raises(ValueError, match="amplitude_m must be >= 0"):
        Terrain(amplitude_m)
