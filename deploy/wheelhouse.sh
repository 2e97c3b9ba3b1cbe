#!/usr/bin/env bash
# Build an offline wheelhouse for an edge box: the pinspect wheel and every wheel its device extras
# need, for the box's CPU and Python, so `install.sh --wheelhouse DIR` needs no network there.
#
#   deploy/wheelhouse.sh -o DIR [--arch x86_64|aarch64] [--extras device[,oak]] [--python 3.11] [--glibc 2.36] [--wheel FILE]
#
# Runs on any machine with network (the box's CPU need not match: pip fetches wheels by platform
# tag, binary wheels only). --glibc is the box's glibc (Debian 12: 2.36, Ubuntu 22.04: 2.35); wheels
# for it or older (manylinux_2_17 .. that) are taken. --wheel uses a built pinspect wheel instead of
# building one from this source tree. The `journald` extra (systemd-python) has no wheels: on the
# box use Debian's python3-systemd instead (install.sh --journald).
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
src=$(dirname "$here")
out=""
arch=$(uname -m)
extras=device
python_version=3.11
glibc=2.36
wheel=""
python=${PYTHON:-python3}
usage() { sed -n '5p' "$0" >&2; exit 2; }
while (($#)); do
  case "$1" in
    -o|--out) out=${2:?$1 needs a folder}; shift 2 ;;
    --arch) arch=${2:?--arch needs x86_64 or aarch64}; shift 2 ;;
    --extras) extras=${2:?--extras needs a list, e.g. device,oak}; shift 2 ;;
    --python) python_version=${2:?--python needs a version, e.g. 3.11}; shift 2 ;;
    --glibc) glibc=${2:?--glibc needs a version, e.g. 2.36}; shift 2 ;;
    --wheel) wheel=${2:?--wheel needs a file}; shift 2 ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "wheelhouse.sh: unknown option $1" >&2; usage ;;
  esac
done
fail() { echo "wheelhouse.sh: $*" >&2; exit 2; }
[ -n "$out" ] || fail "-o DIR is required"
case "$arch" in x86_64|aarch64) ;; *) fail "--arch must be x86_64 or aarch64, got $arch" ;; esac
[[ "$python_version" =~ ^3\.[0-9]+$ ]] || fail "--python must be like 3.11, got $python_version"
[[ "$glibc" =~ ^2\.([0-9]+)$ ]] && ((BASH_REMATCH[1] >= 17)) || fail "--glibc must be 2.17 or newer, like 2.36, got $glibc"
[[ ",$extras," != *,journald,* ]] || fail "the journald extra has no wheels (systemd-python builds from source): use install.sh --journald (Debian's python3-systemd) on the box"
[[ "$extras" =~ ^[a-z]+(,[a-z]+)*$ ]] || fail "--extras must be a comma-separated list like device,oak, got $extras"
if [ -n "$wheel" ] && [ ! -f "$wheel" ]; then fail "$wheel: no such wheel"; fi

mkdir -p "$out"
if [ -z "$wheel" ]; then
  # build from a copy of the files git would commit: setuptools' build/ in the tree keeps stale modules
  tree=$(mktemp -d)
  trap 'rm -rf "$tree"' EXIT
  if git -C "$src" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
    (cd "$src" && git ls-files -z --cached --others --exclude-standard | tar --null -T - --ignore-failed-read -cf -) | tar -C "$tree" -xf -
  else
    cp -r "$src/." "$tree"
  fi
  # the copy has no git to ask for the version: stamp the source tree's own into it (service/_version.py)
  version=$(cd "$src" && PYTHONPATH="$src" "$python" -c 'import service; print(service.__version__)') || fail "cannot read the version of $src"
  printf '"""Written by deploy/wheelhouse.sh from the source checkout."""\nVERSION = %s\n' "'$version'" > "$tree/service/_stamped_version.py"
  rm -f "$out"/pinspect-*.whl
  "$python" -m pip wheel -q --no-deps -w "$out" "$tree"
  wheel=$(ls "$out"/pinspect-*.whl)
elif [ "$(cd "$(dirname "$wheel")" && pwd)" != "$(cd "$out" && pwd)" ]; then
  rm -f "$out"/pinspect-*.whl
  cp "$wheel" "$out/"
fi
wheel=$out/$(basename "$wheel")

# manylinux_2_17 .. manylinux_2_<glibc>, plus the legacy alias of 2_17 that older wheels carry
platforms=(--platform "manylinux2014_$arch")
for ((minor = ${glibc#2.}; minor >= 17; minor--)); do platforms+=(--platform "manylinux_2_${minor}_$arch"); done
abi=cp${python_version/./}
"$python" -m pip download -q --only-binary=:all: "${platforms[@]}" --implementation cp \
  --python-version "$python_version" --abi "$abi" -d "$out" "$wheel[$extras]"
echo "wheelhouse.sh: $out: $(ls "$out" | wc -l) wheels, $(du -sh "$out" | cut -f1), for $arch, Python $python_version, glibc >= $glibc, extras [$extras]"
