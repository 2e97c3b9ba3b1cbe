#!/usr/bin/env bash
# Set up an environment: the Debian packages the chosen extras need (installed when root, else named),
# a venv, the project with those extras.
# Usage: scripts/bootstrap.sh VENV EXTRAS   e.g. scripts/bootstrap.sh .venv setup,device (make demo)
set -euo pipefail
venv=${1:-.venv}
extras=${2:-setup,device}

# Always: venv support, and EGL rendering on the CPU (Mesa llvmpipe; moderngl's renderer, and the
# device's tests render too). Per extra:
#   journald  what systemd-python builds against: a C compiler, the Python headers, libsystemd
#   dev       the test run's tools: Debian's python3-systemd (the compiler-free journald of
#             `deploy/install.sh --journald`, tests/packaging), the KiCad 3-D models (pin network tests),
#             mbpoll (an independent Modbus master for the register map), systemd (systemd-analyze checks
#             the unit), chromium (the headless browser the commissioning page is tested in)
# The device itself needs none of the build tools.
debs=(python3-venv libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri)
has_extra() { [[ ",$extras," == *",$1,"* ]]; }
if has_extra journald; then debs+=(python3-dev gcc libsystemd-dev pkg-config); fi
if has_extra dev; then debs+=(python3-systemd kicad-packages3d mbpoll systemd chromium); fi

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
    echo "bootstrap: install them with: sudo apt-get install --no-install-recommends ${missing[*]}" >&2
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
# the train extra pins torch==2.13.0+cpu (pyproject.toml): pip finds it on this project's machines; elsewhere
# set PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
"$venv/bin/python" -m pip install -q -e ".[${extras}]"
echo "bootstrap: $venv ready with extras [$extras]"
