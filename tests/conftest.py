"""Property tests must not depend on how busy the machine is: no per-example deadline and no
check of how fast inputs are generated (shared CI machines are slow at random moments)."""

from hypothesis import HealthCheck, settings

settings.register_profile("shared-machine", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("shared-machine")
