"""The part bundle: one versioned, verifiable file holding everything the device needs for a part.

A bundle (``PART-VERSION.pinb``) is a zip archive with exactly these members:

- ``manifest.yaml``: schema version, part id and version, creation time, tool
  version, CAD file and sha256, grasp, camera, inspection pose, search ranges,
  pins, inspection method and cut-offs (written by ``setup_tools``);
- ``arrays/NAME.npy``: plain numeric arrays (loaded with ``allow_pickle=False``);
- ``preview.png`` (optional): a picture for a person;
- ``SHA256SUMS``: ``<hex>  <member>`` for every other member;
- ``SHA256SUMS.sig`` (optional): ed25519 signature of ``SHA256SUMS``.

Reading verifies before anything is used: member names (no absolute paths, no
``..``, no links, nothing unlisted), sizes (the file, each member by its kind and
all of them together, from the zip directory: an archive bomb is refused before it
is inflated), checksums, when required the signature, the manifest's YAML on the
parser's events (no anchors or aliases, bounded depth and node count: an alias bomb
or 100,000 nested ``[`` never becomes a Python object), and then the content
against the declared contract (``service.bundle.contract``: every manifest key and
array the device reads, with types, shapes, ranges and caps).  Writing
checks the same contract first, so the build cannot write a bundle the device
would refuse.  Every refusal is a ``BundleError`` with one line naming the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import re
import stat
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from service.bundle.contract import (
    MAX_ARRAY_BYTES,
    MAX_INFLATED_BYTES,
    MAX_MANIFEST_BYTES,
    MAX_MANIFEST_DEPTH,
    MAX_MANIFEST_NODES,
    MAX_PREVIEW_BYTES,
    READABLE_SCHEMAS,
    SCHEMA_VERSION,
    check_arrays,
    check_manifest,
)
from service.core.atomic_file import atomic_write
from service.core.config_schema import ConfigError
from service.core.errors import UserError

SUFFIX = ".pinb"
MANIFEST = "manifest.yaml"
SUMS = "SHA256SUMS"
SIGNATURE = "SHA256SUMS.sig"
PREVIEW = "preview.png"
_ARRAY_NAME = re.compile(r"^arrays/([A-Za-z0-9_.-]{1,100})\.npy$")
MAX_MEMBER_BYTES = MAX_ARRAY_BYTES
MAX_TOTAL_BYTES = MAX_INFLATED_BYTES
MAX_MEMBERS = 64  # the contract declares 17 arrays per view (at most 3), plus manifest, sums, signature, preview
_MEMBER_LIMITS = {MANIFEST: MAX_MANIFEST_BYTES, SUMS: 64 * 2**10, SIGNATURE: 1024, PREVIEW: MAX_PREVIEW_BYTES}
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml when built with it: 5-7x faster
_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed member timestamps: same content, same bytes


class BundleError(UserError):
    """A bundle that must not be used (corrupt, tampered, foreign or unsigned); one-line message."""


@dataclass(frozen=True)
class Bundle:
    """A verified bundle: its manifest, arrays and preview."""

    path: Path
    manifest: dict
    arrays: dict
    preview_png: bytes | None
    signed_by: str | None  # hex of the trusted public key that verified it, if any

    @property
    def part_id(self) -> str:
        return self.manifest["part"]["id"]

    @property
    def version(self) -> int:
        return int(self.manifest["part"]["version"])

    def array(self, name: str) -> np.ndarray:
        try:
            return self.arrays[name]
        except KeyError:
            raise BundleError(f"{self.path}: bundle has no array '{name}'") from None

    def with_search(self, **values) -> "Bundle":
        """This bundle with its manifest's ``search`` entries ``values`` replaced (a recipe's minimum score,
        commissioning's trial thresholds); arrays shared, nothing re-verified."""
        m = self.manifest
        return dataclasses.replace(self, manifest={**m, "search": {**m["search"], **values}})

    def nbytes(self) -> int:
        """Memory held by the arrays."""
        return int(sum(a.nbytes for a in self.arrays.values()))


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write_bundle(
    path: str | Path,
    manifest: dict,
    arrays: dict,
    *,
    preview_png: bytes | None = None,
    signing_key: bytes | None = None,
) -> Path:
    """Write a bundle atomically (temp file + rename); ``signing_key``: raw 32-byte ed25519 private key."""
    path = Path(path)
    manifest = check_manifest(manifest, "manifest to write")  # a ConfigError here is a bug in the build
    problem = check_arrays({k: np.asarray(v) for k, v in arrays.items()}, manifest, "arrays to write")
    if problem:
        raise ValueError(problem)
    members: list[tuple[str, bytes]] = [(MANIFEST, yaml.safe_dump(manifest, sort_keys=False).encode())]
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        member = f"arrays/{name}.npy"
        buf = io.BytesIO()
        np.save(buf, a, allow_pickle=False)
        members.append((member, buf.getvalue()))
    if preview_png is not None:
        members.append((PREVIEW, preview_png))
    sums = "".join(f"{_sha256(data)}  {name}\n" for name, data in members).encode()
    members.append((SUMS, sums))
    if signing_key is not None:
        members.append((SIGNATURE, sign(sums, signing_key)))

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members:
            info = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (stat.S_IFREG | 0o644) << 16
            z.writestr(info, data)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, buf.getvalue())
    return path


def read_bundle(path: str | Path, *, trusted_keys: tuple[bytes, ...] = (), require_signature: bool | None = None) -> Bundle:
    """Open and verify a bundle; raises ``BundleError`` for anything that must not be used.

    ``trusted_keys``: raw 32-byte ed25519 public keys.  When any is given a valid
    signature by one of them is required (``require_signature`` overrides).
    """
    path = Path(path)
    require = bool(trusted_keys) if require_signature is None else require_signature
    members = _read_members(path)
    names = set(members)
    if MANIFEST not in names or SUMS not in names:
        raise BundleError(f"{path}: not a pinspect bundle (no {MANIFEST} / {SUMS})")
    listed = _parse_sums(path, members[SUMS])
    unlisted = names - set(listed) - {SUMS, SIGNATURE}
    if unlisted:
        raise BundleError(f"{path}: member '{sorted(unlisted)[0]}' is not in {SUMS}")
    for name, digest in listed.items():
        if name not in members:
            raise BundleError(f"{path}: {SUMS} lists '{name}', which the archive lacks")
        if _sha256(members[name]) != digest:
            raise BundleError(f"{path}: checksum mismatch for '{name}' (the bundle was changed or damaged)")
    signed_by = None
    if SIGNATURE in members:
        signed_by = _check_signature(path, members[SUMS], members[SIGNATURE], trusted_keys) if trusted_keys else None
    if require and signed_by is None:
        none = "" if trusted_keys else " (no trusted key is configured: bundles.trusted_keys, or bundles.allow_unsigned in a lab)"
        raise BundleError(f"{path}: bundle is not signed by a trusted key{none}")
    manifest = _parse_manifest(path, members.pop(MANIFEST))
    arrays = {}
    for name in [n for n in members if _ARRAY_NAME.match(n)]:  # each member's bytes freed once loaded
        arrays[_ARRAY_NAME.match(name).group(1)] = _load_array(path, name, members.pop(name))
    problem = check_arrays(arrays, manifest, str(path))
    if problem:
        raise BundleError(problem)
    return Bundle(path=path, manifest=manifest, arrays=arrays, preview_png=members.get(PREVIEW), signed_by=signed_by)


def read_manifest(path: str | Path) -> dict:
    """The validated manifest alone (no checksums, signature or arrays): for listings of bundles already
    verified, e.g. at install; raises ``BundleError``."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            if z.getinfo(MANIFEST).file_size > MAX_MEMBER_BYTES:
                raise BundleError(f"{path}: {MANIFEST} over the {MAX_MEMBER_BYTES} bytes a member may take")
            data = z.read(MANIFEST)
    except (KeyError, zipfile.BadZipFile, OSError) as e:
        raise BundleError(f"{path}: no readable {MANIFEST} ({e})") from None
    return _parse_manifest(path, data)


def _parse_manifest(path: Path, data: bytes) -> dict:
    """The manifest, validated against the contract (defaults filled in)."""
    try:
        text = data.decode()
        _check_yaml_events(path, text)
        manifest = yaml.load(text, Loader=_YAML_LOADER)
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise BundleError(f"{path}: {MANIFEST} is not valid YAML: {first}") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{path}: {MANIFEST} is not a mapping")
    if manifest.get("schema_version") not in READABLE_SCHEMAS:
        older = ", ".join(str(v) for v in READABLE_SCHEMAS if v != SCHEMA_VERSION)
        raise BundleError(
            f"{path}: schema version {manifest.get('schema_version')!r}, this software reads {SCHEMA_VERSION} (and {older})"
        )
    try:
        return check_manifest(manifest, f"{path}: {MANIFEST}")
    except ConfigError as e:
        raise BundleError(str(e)) from None


def _check_yaml_events(path: Path, text: str) -> None:
    """Refuse anchors/aliases, nesting deeper than MAX_MANIFEST_DEPTH and more than MAX_MANIFEST_NODES nodes,
    on the parser's event stream: nothing is composed, so a hostile document costs at most the scan up to the
    first violation."""
    depth = nodes = 0
    for event in yaml.parse(text, Loader=_YAML_LOADER):
        line = event.start_mark.line + 1 if event.start_mark else "?"
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None):
            raise BundleError(f"{path}: {MANIFEST}:{line}: YAML anchors and aliases are not allowed in a bundle")
        if isinstance(event, (yaml.ScalarEvent, yaml.CollectionStartEvent)):
            nodes += 1
            if nodes > MAX_MANIFEST_NODES:
                raise BundleError(f"{path}: {MANIFEST}:{line}: more than {MAX_MANIFEST_NODES} YAML nodes")
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_MANIFEST_DEPTH:
                raise BundleError(f"{path}: {MANIFEST}:{line}: nested deeper than {MAX_MANIFEST_DEPTH} levels")
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1


def _load_array(path: Path, name: str, data: bytes) -> np.ndarray:
    """A plain numeric .npy whose header agrees with its size (checked before anything is allocated)."""
    f = io.BytesIO(data)
    try:
        header = _NPY_HEADERS.get(np.lib.format.read_magic(f))
        if header is None:
            raise ValueError("unsupported .npy format version")
        shape, _, dtype = header(f)
    except (ValueError, SyntaxError, TypeError) as e:
        raise BundleError(f"{path}: array '{name}' is not a plain numeric .npy: {e}") from None
    if dtype.hasobject or dtype.kind not in "biuf":
        raise BundleError(f"{path}: array '{name}' has dtype {dtype}; bundles hold numeric arrays only")
    if int(np.prod(shape, dtype=object)) * dtype.itemsize != len(data) - f.tell():
        raise BundleError(f"{path}: array '{name}' header says shape {shape}, which its {len(data)} bytes do not hold")
    return np.load(io.BytesIO(data), allow_pickle=False)


def _read_members(path: Path) -> dict[str, bytes]:
    """All members, checked for names, types and sizes before they are inflated."""
    try:
        size = path.stat().st_size
        if size > MAX_TOTAL_BYTES:
            raise BundleError(f"{path}: {size} bytes, over the {MAX_TOTAL_BYTES} a bundle may take")
        z = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise BundleError(f"{path}: file not found") from None
    except (zipfile.BadZipFile, OSError) as e:
        raise BundleError(f"{path}: not a readable bundle archive ({e})") from None
    with z:
        infos = z.infolist()
        if len(infos) > MAX_MEMBERS:
            raise BundleError(f"{path}: {len(infos)} members, more than a bundle may hold")
        total = 0
        seen = set()
        for info in infos:
            name = info.filename
            if name in seen:
                raise BundleError(f"{path}: member '{name}' appears twice")
            seen.add(name)
            if name.startswith("/") or "\\" in name or ".." in name.split("/") or re.match(r"^[A-Za-z]:", name):
                raise BundleError(f"{path}: unsafe member name '{name}'")
            if not (name in (MANIFEST, SUMS, SIGNATURE, PREVIEW) or _ARRAY_NAME.match(name)):
                raise BundleError(f"{path}: unexpected member '{name}'")
            kind = stat.S_IFMT(info.external_attr >> 16)  # 0 when the archiver recorded no file type
            if kind and kind != stat.S_IFREG:
                raise BundleError(f"{path}: member '{name}' is not a regular file (links are refused)")
            limit = _MEMBER_LIMITS.get(name, MAX_MEMBER_BYTES)
            if info.file_size > limit:
                raise BundleError(f"{path}: member '{name}' is {info.file_size} bytes, over the {limit} limit")
            total += info.file_size
            if total > MAX_TOTAL_BYTES:
                raise BundleError(f"{path}: members add up to over {MAX_TOTAL_BYTES} bytes")
        out = {}
        for info in infos:
            try:
                with z.open(info) as f:
                    data = f.read(info.file_size + 1)
            except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
                raise BundleError(f"{path}: member '{info.filename}' is damaged ({e})") from None
            if len(data) != info.file_size:
                raise BundleError(f"{path}: member '{info.filename}' does not match its declared size")
            out[info.filename] = data
    return out


def _parse_sums(path: Path, data: bytes) -> dict[str, str]:
    out = {}
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise BundleError(f"{path}: {SUMS} is not ASCII text") from None
    for n, line in enumerate(text.splitlines(), 1):
        m = re.fullmatch(r"([0-9a-f]{64})  (\S+)", line)
        if not m:
            raise BundleError(f"{path}: {SUMS} line {n} is malformed")
        out[m.group(2)] = m.group(1)
    return out


def sign(data: bytes, private_key: bytes) -> bytes:
    """ed25519 signature of ``data`` with a raw 32-byte private key (needs the `cryptography` package)."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    return Ed25519PrivateKey.from_private_bytes(private_key).sign(data)


def _check_signature(path: Path, sums: bytes, signature: bytes, trusted_keys) -> str:
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    except ImportError:
        raise BundleError(f"{path}: checking its signature needs the cryptography package (pinspect[device])") from None

    for key in trusted_keys:
        try:
            Ed25519PublicKey.from_public_bytes(key).verify(signature, sums)
            return key.hex()
        except (InvalidSignature, ValueError):
            continue
    raise BundleError(f"{path}: signature does not verify with any trusted key")


def generate_key_pair() -> tuple[bytes, bytes]:
    """(private, public) raw 32-byte ed25519 keys."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    raw = serialization.Encoding.Raw
    private = key.private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())
    public = key.public_key().public_bytes(raw, serialization.PublicFormat.Raw)
    return private, public
