"""The device's bundle store: installed part bundles, one active version per part, rollback.

Layout (under ``state.dir``, default ``/var/lib/pinspect``)::

    bundles/PART/VERSION.pinb   verified copies, the newest ``bundles.keep_versions`` kept
    bundles/PART/active         the active version's number (one line), replaced in one rename
    bundles/PART/loaded         the last version the daemon loaded (verified and its inspector built)
    bundles/.lock               held while anything changes the store (one writer at a time)

A bundle is verified (names, sizes, checksums, schema and its signature by a
trusted key, unless ``bundles.allow_unsigned``) before anything is written, and the
copy is verified again before the rename that makes it visible: a crash mid-install
leaves at most a hidden temp file, which the next store operation removes, never a
half bundle, and never changes what is active.  Pruning keeps the active version
and the last one that loaded, so a broken newer version never costs the part its
last good one.  The daemon resolves a recipe's ``part`` through ``active_path``
(falling back to ``loaded_path``) and watches ``active``'s mtime to take an
activation between cycles.
"""

from __future__ import annotations

import fcntl
import os
import re
import shlex
import subprocess
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

from service.bundle.archive import SUFFIX, Bundle, BundleError, read_bundle, read_manifest
from service.bundle.contract import part_id_problem
from service.core.atomic_file import atomic_write
from service.core.errors import UserError

ACTIVE = "active"
LOADED = "loaded"
_VERSION_FILE = re.compile(r"^([1-9][0-9]*)" + re.escape(SUFFIX) + "$")


class StoreError(UserError):
    """A store operation refused (unknown part or version, the active version, a clash); one line."""


def check_part_id(part_id: str) -> str:
    """A part id is a folder name in the store: letters, digits, ``_.-``, not starting with a dot."""
    problem = part_id_problem(part_id)
    if problem:
        raise StoreError(f"part id {problem}")
    return part_id


class BundleStore:
    """``root`` (``STATE_DIR/bundles``); every bundle must be signed by one of ``trusted_keys`` (raw ed25519
    public keys) unless ``allow_unsigned`` (a lab: a signature present is still checked)."""

    def __init__(self, root: str | Path, *, trusted_keys: tuple[bytes, ...] = (), keep_versions: int = 3,
                 allow_unsigned: bool = False):
        self.root = Path(root)
        self.trusted_keys = tuple(trusted_keys)
        self.keep_versions = keep_versions
        self.allow_unsigned = allow_unsigned

    # --- reading ------------------------------------------------------------------------------
    def _part_dir(self, part_id: str) -> Path:
        return self.root / check_part_id(part_id)

    def bundle_path(self, part_id: str, version: int) -> Path:
        return self._part_dir(part_id) / f"{int(version)}{SUFFIX}"

    def versions(self, part_id: str) -> list[int]:
        """Installed versions of ``part_id``, oldest first."""
        folder = self._part_dir(part_id)
        if not folder.is_dir():
            return []
        return sorted(int(m.group(1)) for p in folder.iterdir() if (m := _VERSION_FILE.match(p.name)))

    def parts(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and part_id_problem(p.name) is None)

    def pointer(self, part_id: str) -> Path:
        return self._part_dir(part_id) / ACTIVE

    def _read_version(self, file: Path) -> int | None:
        try:
            text = file.read_text().strip()
        except FileNotFoundError:
            return None
        if not text.isdigit():
            raise StoreError(f"{file}: not a version number ({text[:20]!r})")
        return int(text)

    def active_version(self, part_id: str) -> int | None:
        return self._read_version(self.pointer(part_id))

    def loaded_version(self, part_id: str) -> int | None:
        """The last version the daemon loaded, if it is still installed."""
        version = self._read_version(self._part_dir(part_id) / LOADED)
        return version if version is not None and self.bundle_path(part_id, version).exists() else None

    def active_path(self, part_id: str) -> Path:
        """The active bundle file of ``part_id``; ``StoreError`` when none is active."""
        version = self.active_version(part_id)
        if version is None:
            raise StoreError(f"part '{part_id}': no active version in {self.root} (pinspect bundle install / activate)")
        return self.bundle_path(part_id, version)

    def read(self, path: str | Path) -> Bundle:
        """Verify a bundle file with this store's trusted keys and signature rule."""
        return read_bundle(path, trusted_keys=self.trusted_keys, require_signature=not self.allow_unsigned)

    def listing(self) -> list[dict]:
        return [
            {
                "part": part,
                "active": self.active_version(part),
                "loaded": self.loaded_version(part),
                "versions": [
                    {"version": v, "bytes": self.bundle_path(part, v).stat().st_size, "path": str(self.bundle_path(part, v)),
                     "tool_version": _tool_version(self.bundle_path(part, v))}
                    for v in self.versions(part)
                ],
            }
            for part in self.parts()
        ]

    # --- changing -----------------------------------------------------------------------------
    @contextmanager
    def _locked(self):
        """One writer at a time (two installs must not prune or activate past each other).

        Every write to the store happens under this lock, so a temp file found while holding it was left
        by a writer that died (a killed install): it is removed here.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            for temp in self.root.glob("*/.*.tmp"):
                temp.unlink(missing_ok=True)
            yield
        finally:
            os.close(fd)

    def install(self, source: str | Path, *, activate: bool = False) -> dict:
        """Verify ``source`` and copy it in; activated when asked or when the part has no active version.

        Installing a version already present with the same bytes is a no-op; with other bytes it is refused
        (a version number names one content).
        """
        source = Path(source)
        bundle = self.read(source)  # everything verified before the store is touched
        part, version, signed_by = check_part_id(bundle.part_id), bundle.version, bundle.signed_by
        del bundle  # its arrays are not held while the copy is verified again
        data = source.read_bytes()

        def same_bundle(temp: Path) -> None:  # the bytes written are the bytes verified
            copy = self.read(temp)
            if (copy.part_id, copy.version) != (part, version):
                raise BundleError(f"{source}: changed while it was installed")

        with self._locked():
            target = self.bundle_path(part, version)
            if target.exists():
                if target.read_bytes() != data:
                    raise StoreError(f"{part} v{version} is installed with other content; a new build needs a new version")
                installed = False
            else:
                target.parent.mkdir(parents=True, exist_ok=True)
                atomic_write(target, data, check=same_bundle)
                installed = True
            if activate or self.active_version(part) is None:
                self._set_active(part, version)
            pruned = self._prune(part)
        return {"part": part, "version": version, "installed": installed, "path": str(target),
                "active": self.active_version(part), "pruned": pruned, "signed_by": signed_by}

    def activate(self, part_id: str, version: int) -> dict:
        """Make an installed version active, verified first (a damaged copy is never activated)."""
        with self._locked():
            path = self.bundle_path(part_id, version)
            if not path.exists():
                raise StoreError(f"{part_id} v{version} is not installed (installed: {self._installed_text(part_id)})")
            self.read(path)
            previous = self.active_version(part_id)
            self._set_active(part_id, version)
        return {"part": part_id, "active": version, "previous": previous}

    def rollback(self, part_id: str) -> dict:
        """Activate the newest installed version older than the active one."""
        active = self.active_version(part_id)
        if active is None:
            raise StoreError(f"part '{part_id}': nothing is active, nothing to roll back")
        older = [v for v in self.versions(part_id) if v < active]
        if not older:
            raise StoreError(f"{part_id} v{active} is the oldest installed version; nothing to roll back to")
        return self.activate(part_id, older[-1])

    def remove(self, part_id: str, version: int) -> dict:
        with self._locked():
            path = self.bundle_path(part_id, version)
            if not path.exists():
                raise StoreError(f"{part_id} v{version} is not installed (installed: {self._installed_text(part_id)})")
            if self.active_version(part_id) == version:
                raise StoreError(f"{part_id} v{version} is the active version; activate another one first")
            if self.loaded_version(part_id) == version:
                raise StoreError(f"{part_id} v{version} is the last version the daemon loaded (its fallback); "
                                 "activate one that loads first")
            path.unlink()
        return {"part": part_id, "removed": version}

    def mark_loaded(self, part_id: str, version: int) -> None:
        """Record that ``version`` verified and its inspector was built (the daemon, after a load)."""
        with self._locked():
            if self.loaded_version(part_id) != version:
                atomic_write(self._part_dir(part_id) / LOADED, f"{version}\n".encode())

    def loaded_path(self, part_id: str) -> Path | None:
        version = self.loaded_version(part_id)
        return None if version is None else self.bundle_path(part_id, version)

    def _set_active(self, part_id: str, version: int) -> None:
        atomic_write(self.pointer(part_id), f"{version}\n".encode())

    def _prune(self, part_id: str) -> list[int]:
        """Remove the oldest versions beyond ``keep_versions``; the active one and the last one that loaded stay."""
        keep = {self.active_version(part_id), self.loaded_version(part_id)}
        versions = self.versions(part_id)
        removable = [v for v in versions if v not in keep]
        excess = len(versions) - self.keep_versions
        pruned = removable[:max(0, excess)]
        for v in pruned:
            self.bundle_path(part_id, v).unlink()
        return pruned

    def _installed_text(self, part_id: str) -> str:
        return ", ".join(f"v{v}" for v in self.versions(part_id)) or "none"


def _tool_version(path: Path) -> str | None:
    """The pinspect version that built the bundle (``service.__version__`` at build: names the commit)."""
    try:
        return read_manifest(path)["tool_version"]
    except BundleError:
        return None


def store_for(config: dict) -> BundleStore:
    """The store a device config describes (``state.dir``/bundles and the ``bundles`` section)."""
    b = config["bundles"]
    return BundleStore(Path(config["state"]["dir"]) / "bundles", trusted_keys=tuple(bytes.fromhex(k) for k in b["trusted_keys"]),
                       keep_versions=b["keep_versions"], allow_unsigned=b["allow_unsigned"])


def remote_install(host: str, source: str | Path, *, activate: bool = False,
                   runner: Callable[..., subprocess.CompletedProcess] = subprocess.run) -> list[list[str]]:
    """Copy ``source`` to ``host`` with the system's scp and install it there with ``ssh HOST pinspect bundle install``.

    The bundle is verified here first (a damaged file is not sent); the device verifies it again with its own
    trusted keys.  Returns the command lines run; a failing step raises ``UserError``.
    """
    source = Path(source)
    read_bundle(source)
    remote = f"/tmp/pinspect-upload-{os.getpid()}{SUFFIX}"  # no user text in a remote shell line
    install = ["pinspect", "bundle", "install", *(["--activate"] if activate else []), remote]
    commands = [
        ["scp", "-q", "--", str(source), f"{host}:{remote}"],
        ["ssh", "--", host, f"{shlex.join(install)}; status=$?; rm -f {remote}; exit $status"],
    ]
    for argv in commands:
        done = runner(argv)
        if done.returncode != 0:
            raise UserError(f"{argv[0]} to {host} failed (exit {done.returncode}): {shlex.join(argv)}")
    return commands
