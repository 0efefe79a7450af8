"""setup.sh, the README's first command, on a machine whose system Python takes no pip installs
(PEP 668: Debian 12, Ubuntu 23.04 and later)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

SETUP = Path(__file__).resolve().parents[2] / "setup.sh"
SYSTEM_PYTHON = Path("/usr/bin/python3")


def externally_managed(python: Path) -> bool:
    if not python.exists():
        return False
    marker = subprocess.run([python, "-c", "import os, sysconfig; print(os.path.exists(os.path.join("
                             "sysconfig.get_path('stdlib'), 'EXTERNALLY-MANAGED')))"],
                            capture_output=True, text=True, check=True)
    return marker.stdout.strip() == "True"


@pytest.mark.skipif(not externally_managed(SYSTEM_PYTHON), reason="no externally managed system Python here")
def test_setup_stops_before_installing_anything_and_says_how_to_go_on(tmp_path):
    """apt-get, dpkg-query and sudo are stand-ins that note each call: none may come."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").symlink_to(SYSTEM_PYTHON)
    calls = tmp_path / "calls"
    for tool in ("apt-get", "dpkg-query", "sudo"):
        (bin_dir / tool).write_text(f"#!/bin/sh\necho {tool} >> {calls}\n")
        (bin_dir / tool).chmod(0o755)
    done = subprocess.run(["bash", str(SETUP)], capture_output=True, text=True, timeout=60,
                          env={"PATH": f"{bin_dir}:/usr/bin:/bin", "HOME": str(tmp_path)})
    assert done.returncode == 1, done.stderr
    assert f"setup.sh: {bin_dir / 'python3'} is the system's Python, which takes no pip installs" in done.stderr
    assert "python3 -m venv ~/.venvs/roombots && . ~/.venvs/roombots/bin/activate && ./setup.sh" in done.stderr
    assert not calls.exists(), calls.read_text()
