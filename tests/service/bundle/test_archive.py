"""The bundle archive: round trip, and every kind of bad file refused before anything is used."""

import io
import stat
import zipfile

import numpy as np
import pytest
from bundle_support import arrays, manifest, members, zip_members

from service.bundle.archive import BundleError, generate_key_pair, read_bundle, write_bundle
from service.bundle.contract import SCHEMA_VERSION

MANIFEST = manifest("led5mm", 3)
ARRAYS = arrays(fill=0.5)


def _rewrite(src, dst, change):
    """Copy a bundle member by member, letting ``change(name, data)`` return (name, data) or None."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            out = change(info.filename, zin.read(info))
            if out is not None:
                zout.writestr(out[0], out[1])
    return dst


def test_round_trip_keeps_arrays_and_manifest(tmp_path):
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS, preview_png=b"\x89PNG")
    b = read_bundle(p)
    assert b.part_id == "led5mm" and b.version == 3 and b.preview_png == b"\x89PNG"
    for k, v in ARRAYS.items():
        assert np.array_equal(b.arrays[k], v, equal_nan=True) and b.arrays[k].dtype == v.dtype
    assert b.manifest["pins"][0]["tip_mm"] == MANIFEST["pins"][0]["tip_mm"] and b.manifest["grasp"]["tcp_T_g"] is None


def test_same_inputs_same_bytes(tmp_path):
    a = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS).read_bytes()
    b = write_bundle(tmp_path / "b.pinb", MANIFEST, ARRAYS).read_bytes()
    assert a == b


def test_one_changed_byte_fails_verification(tmp_path):
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    bad = _rewrite(p, tmp_path / "bad.pinb",
                   lambda n, d: (n, d[:-1] + bytes([d[-1] ^ 1])) if n.startswith("arrays/tmpl_labels") else (n, d))
    with pytest.raises(BundleError, match="checksum mismatch for 'arrays/tmpl_labels.npy'"):
        read_bundle(bad)


@pytest.mark.parametrize("name", ["../evil.npy", "/etc/passwd", "arrays/../../x.npy", "C:/x.npy", "extra.txt"])
def test_unsafe_or_unexpected_member_names(tmp_path, name):
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    with zipfile.ZipFile(p, "a") as z:
        z.writestr(name, b"x")
    with pytest.raises(BundleError, match="unsafe member name|unexpected member"):
        read_bundle(p)


def test_symlink_member_refused(tmp_path):
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    bad = tmp_path / "link.pinb"
    with zipfile.ZipFile(p) as zin, zipfile.ZipFile(bad, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == "manifest.yaml":
                info.external_attr = (stat.S_IFLNK | 0o777) << 16
            zout.writestr(info, data)
    with pytest.raises(BundleError, match="not a regular file"):
        read_bundle(bad)


def test_archive_bomb_refused_before_inflating(tmp_path, monkeypatch):
    import service.bundle.archive as bundle

    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    monkeypatch.setattr(bundle, "MAX_MEMBER_BYTES", 500)
    with pytest.raises(BundleError, match="over the 500 limit"):
        read_bundle(p)


def test_truncated_archive(tmp_path):
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    data = p.read_bytes()
    (tmp_path / "t.pinb").write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleError, match="not a readable bundle archive"):
        read_bundle(tmp_path / "t.pinb")


def test_wrong_schema_version(tmp_path):
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    import hashlib

    doc = b"schema_version: 99\npart: {id: x, version: 1}\n"
    sums = f"{hashlib.sha256(doc).hexdigest()}  manifest.yaml\n".encode()
    bad = _rewrite(p, tmp_path / "s.pinb", lambda n, d: (n, doc) if n == "manifest.yaml" else
                   ((n, sums) if n == "SHA256SUMS" else None))
    with pytest.raises(BundleError, match=f"schema version 99, this software reads {SCHEMA_VERSION}"):
        read_bundle(bad)


def test_pickled_array_refused(tmp_path):
    obj = io.BytesIO()
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    contents = members(p)
    contents["arrays/tmpl_labels.npy"] = obj.getvalue()
    with pytest.raises(BundleError, match="array 'arrays/tmpl_labels.npy' has dtype object; bundles hold numeric arrays only"):
        read_bundle(zip_members(tmp_path / "p.pinb", contents))


def _npy_claiming(shape: tuple, payload: bytes) -> bytes:
    """A version-1.0 .npy whose header claims ``shape`` (int16) in front of ``payload``."""
    header = repr({"descr": "<i2", "fortran_order": False, "shape": shape}).encode("latin1")
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    return np.lib.format.magic(1, 0) + len(header).to_bytes(2, "little") + header + payload


def test_npy_header_that_its_bytes_do_not_hold_is_refused_before_allocating(tmp_path):
    p = write_bundle(tmp_path / "a.pinb", MANIFEST, ARRAYS)
    assert np.array_equal(np.load(io.BytesIO(_npy_claiming((6,), ARRAYS["tmpl_labels"].tobytes()))), ARRAYS["tmpl_labels"])
    contents = members(p)
    contents["arrays/tmpl_labels.npy"] = _npy_claiming((10**12,), ARRAYS["tmpl_labels"].tobytes())
    with pytest.raises(BundleError, match=r"header says shape \(1000000000000,\), which its \d+ bytes do not hold"):
        read_bundle(zip_members(tmp_path / "h.pinb", contents))


def test_signatures(tmp_path):
    private, public = generate_key_pair()
    _, other_public = generate_key_pair()
    signed = write_bundle(tmp_path / "s.pinb", MANIFEST, ARRAYS, signing_key=private)
    unsigned = write_bundle(tmp_path / "u.pinb", MANIFEST, ARRAYS)
    assert read_bundle(signed, trusted_keys=(public,)).signed_by == public.hex()
    with pytest.raises(BundleError, match="does not verify with any trusted key"):
        read_bundle(signed, trusted_keys=(other_public,))
    with pytest.raises(BundleError, match="not signed by a trusted key"):
        read_bundle(unsigned, trusted_keys=(public,))
    assert read_bundle(unsigned).signed_by is None
