#!/usr/bin/env bash
# Everything the project needs on a Debian/Ubuntu machine: the system libraries for headless
# rendering (EGL with Mesa's software renderer) and network namespaces (iproute2, used by the
# multi-host test), then the project itself with its test extra.
set -euo pipefail
cd "$(dirname "$0")"
# Debian 12, Ubuntu 23.04 and later refuse pip installs into the system's Python (PEP 668):
# say so before anything is installed, with the way round it.
python3 - <<'PYTHON'
import os, sys, sysconfig
marker = os.path.join(sysconfig.get_path("stdlib"), "EXTERNALLY-MANAGED")
overridden = os.environ.get("PIP_BREAK_SYSTEM_PACKAGES", "").lower() in ("1", "y", "yes", "t", "true", "on")  # as pip reads it
if sys.prefix == sys.base_prefix and os.path.exists(marker) and not overridden:
    sys.exit(f"setup.sh: {sys.executable} is the system's Python, which takes no pip installs ({marker});\n"
             "make a virtual environment (on Debian: apt install python3-venv) and run setup.sh in it:\n"
             "  python3 -m venv ~/.venvs/roombots && . ~/.venvs/roombots/bin/activate && ./setup.sh\n"
             "(or, at your Python's risk, PIP_BREAK_SYSTEM_PACKAGES=1 ./setup.sh)")
PYTHON
packages=(libegl1 libegl-mesa0 libgl1-mesa-dri iproute2)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
fi
python3 -m pip install -q -e '.[test]'
command -v roombots > /dev/null || echo "setup.sh: roombots is installed but not on your PATH: add pip's" \
  "scripts directory to it ($(python3 -m site --user-base)/bin for a user install), or use python3 -m launch" >&2
