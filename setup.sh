#!/usr/bin/env bash
# Everything the project needs on a Debian/Ubuntu machine: the system libraries for headless
# rendering (EGL with Mesa's software renderer) and network namespaces (iproute2, used by the
# multi-host test), then the project itself with its test extra.
set -euo pipefail
cd "$(dirname "$0")"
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
