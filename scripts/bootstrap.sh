#!/usr/bin/env bash
# Set up the development environment: Debian packages (when root), a venv, the project with extras.
# Usage: scripts/bootstrap.sh VENV EXTRAS   e.g. scripts/bootstrap.sh .venv setup,dev
set -euo pipefail
venv=${1:-.venv}
extras=${2:-setup,dev}

# EGL rendering on the CPU (Mesa llvmpipe), venv support, what the journald extra (systemd-python)
# builds against (a C compiler, the Python headers, libsystemd), Debian's python3-systemd (the
# compiler-free journald of `deploy/install.sh --journald`, tested in tests/packaging), the KiCad 3-D
# models (pin network tests), mbpoll (an independent Modbus master the tests check the register map
# with), systemd (systemd-analyze checks the unit), chromium (the headless browser the commissioning
# page is tested in). The device itself needs none of the build tools.
debs=(python3-venv python3-dev gcc libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libsystemd-dev pkg-config python3-systemd kicad-packages3d mbpoll systemd chromium)

missing=()
for p in "${debs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "bootstrap: installing Debian packages: ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "bootstrap: missing Debian packages: ${missing[*]}" >&2
    echo "bootstrap: install them with: sudo apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi

python=${PYTHON:-python3}
if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 10))'; then
  echo "bootstrap: Python >= 3.10 is needed, $python is $("$python" --version 2>&1)" >&2
  exit 1
fi
[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip >/dev/null
# torch only for training: pin the CPU build (a plain 'torch' pulls a multi-GB CUDA build)
"$venv/bin/python" -m pip install -q -e ".[${extras}]"
echo "bootstrap: $venv ready with extras [$extras]"
