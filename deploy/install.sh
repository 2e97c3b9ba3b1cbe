#!/usr/bin/env bash
# Install (or update, or remove) pinspect on a Debian/Ubuntu edge box. Idempotent: run it again to update.
#
#   sudo deploy/install.sh [--wheelhouse DIR | --wheel FILE] [--extras device[,oak]] [--journald] [--prefix DIR] [--destdir DIR] [--no-pip] [--uninstall]
#
# Installs: a venv under PREFIX (/opt/pinspect) with the --extras (default `device`; add `oak` for an
# OAK camera), from --wheelhouse (offline: the pinspect wheel and its dependencies, built with
# deploy/wheelhouse.sh), --wheel or this source tree; /usr/local/bin/pinspect; the systemd unit; the
# OAK udev rule; the example config as /etc/pinspect/pinspect.yaml (only if absent: an existing config
# is never touched); the unit's IP filter drop-in from the config (deploy/ip_filter.py, rewritten every
# time: run it again after editing modbus.write_allow / read_allow); the `pinspect` system user and group. --journald logs to journald through Debian's
# python3-systemd (a venv with --system-site-packages; no compiler); without it the daemon logs plain
# text to the journal's stdout stream. --destdir (or DESTDIR) installs into a staging root instead and
# skips what changes the running system (apt, useradd, chown, systemctl, udevadm); --no-pip skips the
# venv. The matcher's compiled kernels are compiled into the unit's cache (/var/cache/pinspect/numba).
# --uninstall removes the venv, the kernels' cache, the link, the unit and the rule; config and state are kept.
# Network: none with --wheelhouse (apt only for python3-venv / python3-systemd when they are missing);
# else pip's index.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
src=$(dirname "$here")
prefix=/opt/pinspect
destdir=${DESTDIR:-}
wheel=""
wheelhouse=""
extras=device
journald=0
pip=1
uninstall=0
usage() { sed -n '4p' "$0" >&2; exit 2; }
while (($#)); do
  case "$1" in
    --prefix) prefix=${2:?--prefix needs a folder}; shift 2 ;;
    --destdir) destdir=${2:?--destdir needs a folder}; shift 2 ;;
    --wheel) wheel=${2:?--wheel needs a file}; shift 2 ;;
    --wheelhouse) wheelhouse=${2:?--wheelhouse needs a folder}; shift 2 ;;
    --extras) extras=${2:?--extras needs a list, e.g. device,oak}; shift 2 ;;
    --journald) journald=1; shift ;;
    --no-pip) pip=0; shift ;;
    --uninstall) uninstall=1; shift ;;
    -h|--help) sed -n '2,18p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1" >&2; usage ;;
  esac
done
case "$prefix" in /*) ;; *) echo "install.sh: --prefix must be absolute, got $prefix" >&2; exit 2 ;; esac
if [ -n "$wheel" ] && [ ! -f "$wheel" ]; then echo "install.sh: $wheel: no such wheel" >&2; exit 2; fi
if [ -n "$wheelhouse" ]; then
  [ -z "$wheel" ] || { echo "install.sh: give --wheelhouse or --wheel, not both" >&2; exit 2; }
  [ -d "$wheelhouse" ] || { echo "install.sh: $wheelhouse: no such folder" >&2; exit 2; }
  wheels=("$wheelhouse"/pinspect-*.whl)
  ((${#wheels[@]} == 1)) && [ -f "${wheels[0]}" ] || { echo "install.sh: $wheelhouse: needs exactly one pinspect-*.whl (build it with deploy/wheelhouse.sh)" >&2; exit 2; }
  wheel=${wheels[0]}
fi
[[ "$extras" =~ ^[a-z]+(,[a-z]+)*$ ]] || { echo "install.sh: --extras must be a comma-separated list like device,oak, got $extras" >&2; exit 2; }
[[ ",$extras," != *,journald,* ]] || { echo "install.sh: use --journald (Debian's python3-systemd) instead of the journald extra: it would need a compiler" >&2; exit 2; }
live=1
[ -n "$destdir" ] && live=0 && destdir=$(mkdir -p "$destdir" && cd "$destdir" && pwd)
if ((live)) && [ "$(id -u)" != 0 ]; then echo "install.sh: run as root (or give --destdir for a staging root)" >&2; exit 2; fi

root=$destdir
unit=$root/etc/systemd/system/pinspect.service
rule=$root/etc/udev/rules.d/60-pinspect-oak.rules
ipfilter=$unit.d/50-ip-filter.conf
link=$root/usr/local/bin/pinspect
numba_cache=/var/cache/pinspect/numba  # pinspect.service's NUMBA_CACHE_DIR
say() { echo "install.sh: $*"; }

reload_system() {
  if ((live)); then
    systemctl daemon-reload || true
    udevadm control --reload-rules && udevadm trigger --subsystem-match=usb --attr-match=idVendor=03e7 || true
  fi
}

if ((uninstall)); then
  if ((live)) && systemctl is-enabled --quiet pinspect.service 2>/dev/null; then systemctl disable --now pinspect.service; fi
  rm -rf "$root$prefix/venv" "$root$numba_cache"
  rm -f "$unit" "$rule" "$ipfilter"
  [ -d "$unit.d" ] && rmdir --ignore-fail-on-non-empty "$unit.d"
  [ -L "$link" ] && rm -f "$link"
  reload_system
  say "removed; kept the config $root/etc/pinspect and the state $root/var/lib/pinspect"
  exit 0
fi

if ((live && pip)); then  # the venv module, and journald's Python module (no compiler: Debian builds it)
  debs=(python3-venv)
  ((journald)) && debs+=(python3-systemd)
  missing=()
  for p in "${debs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if ((${#missing[@]})); then
    say "installing Debian packages: ${missing[*]}"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"; } ||
      { echo "install.sh: apt could not install ${missing[*]} (offline?): install them first, e.g. from the plant's mirror or .deb files" >&2; exit 1; }
  fi
fi

if ((live)) && ! getent passwd pinspect >/dev/null; then
  say "creating the system user pinspect"
  useradd --system --user-group --home-dir /var/lib/pinspect --no-create-home --shell /usr/sbin/nologin pinspect
fi
((live)) && getent group dialout >/dev/null && usermod -a -G dialout pinspect

venv=$root$prefix/venv
if ((pip)); then
  # (re)written every time, so --journald can be added to or dropped from an existing venv
  python3 -m venv $( ((journald)) && echo --system-site-packages) "$venv"
  if [ -n "$wheelhouse" ]; then
    pip_install=("$venv/bin/python" -m pip install -q --no-index --find-links "$wheelhouse")
  else
    pip_install=("$venv/bin/python" -m pip install -q)
    "${pip_install[@]}" --upgrade pip
  fi
  if [ -n "$wheel" ]; then
    "${pip_install[@]}" --upgrade "$(cd "$(dirname "$wheel")" && pwd)/$(basename "$wheel")[$extras]"
  else
    "${pip_install[@]}" --upgrade "$src[$extras]"
  fi
  say "venv $venv: $("$venv/bin/python" "$venv/bin/pinspect" --version)"
  if [ -n "$destdir" ]; then  # the box runs the venv from PREFIX: its scripts must not name the staging root
    grep -rlI --null -F "$venv" "$venv/bin" | xargs -0 -r sed -i "s|$venv|$prefix/venv|g"
  fi
  # the compiled kernels of this version into the unit's cache, so the first start loads them in seconds
  # (compiling takes a minute, and cycles run 3-5x slower meanwhile); numba keys the cache by CPU: a box
  # staged with --destdir on another CPU compiles them at its first start instead
  rm -rf "$root$numba_cache"
  install -d -m 0755 "$root$numba_cache"
  staging=(); [ -n "$destdir" ] && staging=(--staging-root "$destdir")
  if compiled=$(NUMBA_CACHE_DIR=$root$numba_cache "$venv/bin/python" -m service.cli kernels --compile ${staging[@]+"${staging[@]}"}); then
    say "$compiled"
  else
    say "warning: $compiled; the daemon serves the numpy form until it has compiled them itself"
  fi
  ((live)) && chown -R pinspect:pinspect "$(dirname "$root$numba_cache")"
else
  say "--no-pip: venv $venv not touched"
fi

install -d -m 0755 "$root/usr/local/bin" "$root/etc/systemd/system" "$root/etc/udev/rules.d" "$root/etc/pinspect"
ln -sfn "$prefix/venv/bin/pinspect" "$link"
sed "s|/opt/pinspect/venv/|$prefix/venv/|g" "$here/pinspect.service" > "$unit.tmp" && chmod 0644 "$unit.tmp" && mv "$unit.tmp" "$unit"
install -m 0644 "$here/60-pinspect-oak.rules" "$rule"
if [ -e "$root/etc/pinspect/pinspect.yaml" ]; then
  say "kept the existing $root/etc/pinspect/pinspect.yaml"
else
  install -m 0644 "$here/pinspect.example.yaml" "$root/etc/pinspect/pinspect.yaml"
  say "wrote $root/etc/pinspect/pinspect.yaml from the example: set camera, recipes and bundles.trusted_keys"
fi
py=$venv/bin/python; [ -x "$py" ] || py=${PINSPECT_PYTHON:-python3}  # --no-pip: any python with PyYAML
if PYTHONPATH="$src" "$py" "$here/ip_filter.py" "$root/etc/pinspect/pinspect.yaml" -o "$ipfilter"; then
  say "wrote $ipfilter (the hosts of modbus.write_allow / read_allow may reach the daemon)"
else  # fail closed: the unit alone lets localhost through
  rm -f "$ipfilter"
  say "no $ipfilter: the unit lets only localhost through until the config validates (then run install.sh again)"
fi
install -d -m 0750 "$root/var/lib/pinspect" "$root/var/lib/pinspect/bundles"
((live)) && chown pinspect:pinspect "$root/var/lib/pinspect" "$root/var/lib/pinspect/bundles"
reload_system
say "installed into ${root:-/}; start with: systemctl enable --now pinspect (bundles: sudo -u pinspect pinspect bundle install FILE)"
