"""Property tests must not depend on how busy the machine is: no per-example deadline and no
check of how fast inputs are generated (shared CI machines are slow at random moments).
And fixtures that several test folders share."""

import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("shared-machine", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("shared-machine")


@pytest.fixture
def unwritable_dir(tmp_path):
    """A directory in which no file can be made: one of our own made read-only, or for root
    (whom no mode stops) sysfs's /sys/fs; the test is skipped where neither is to be had."""
    if os.geteuid() != 0:
        folder = tmp_path / "read-only"
        folder.mkdir(mode=0o555)
        yield folder
        folder.chmod(0o755)
        return
    folder = Path("/sys/fs")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        yield folder
        return
    pytest.skip("no directory refuses root a file here")
