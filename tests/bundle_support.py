"""Small bundles that satisfy the declared contract, for tests that need a bundle but no real part.

``make_bundle`` writes through ``write_bundle`` (so through ``service.bundle.contract``); the
device's daemon and store tests use it with a scripted inspector.  ``repack`` writes an archive by
hand with fresh checksums, as a foreign or hostile producer would, to test what the reader refuses;
``stream_zip`` writes huge members without holding them, and ``command_peaks`` measures what
`pinspect` commands cost (the hostile-bundle tests and ``benchmarks/bench_hostile_bundles.py``).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import yaml

from service.bundle.archive import write_bundle
from service.bundle.contract import ARRAYS, SCHEMA_VERSION, search_rows_arrays

WIDTH, HEIGHT = 80, 60  # the daemon tests' replay frames


def manifest(part_id: str = "testpart", version: int = 1) -> dict:
    """A complete manifest of a two-pin part seen by an 80x60 camera."""
    eye = np.eye(4).tolist()
    cam_T_g = np.eye(4)
    cam_T_g[2, 3] = 150.0
    pins = [{"index": k, "base_mm": [x, 0.0, 0.0], "tip_mm": [x, 0.0, -10.0], "diameter_mm": 0.5,
             "hole_diameter_mm": 0.9, "allowed_deviation_mm": 0.2} for k, x in ((1, -1.27), (2, 1.27))]
    return {
        "schema_version": SCHEMA_VERSION,
        "part": {"id": part_id, "version": version, "name": part_id},
        "created": "2026-12-16T00:00:00+00:00",
        "tool_version": "test",
        "camera": {"width": WIDTH, "height": HEIGHT, "fx": 100.0, "fy": 100.0, "cx": 39.5, "cy": 29.5,
                   "dist": [0.0] * 5},
        "inspection_pose": {"name": "front", "cam_T_g": cam_T_g.tolist()},
        "grasp": {"g_T_obj": eye, "gap_mm": 3.0},
        "search": {"dx_mm": 2.5, "dy_mm": 2.5, "dtheta_deg": 10.0, "angle_step_deg": 5.0, "coarse_level": 2,
                   "min_score": 0.75, "window": [8, 8, 72, 52]},
        "pins": pins,
        "inspection": {"method": "metric", "rule": "test", "guard_band_mm": 0.01, "guard_band_rule": "test"},
    }


def arrays(fill: float = 0.0) -> dict:
    """One template of six model points (body, pin 1, pin 2); ``fill`` varies the content."""
    t, n = 1, 6
    out = {
        "tmpl_angles_deg": np.zeros(t),
        "tmpl_offsets": np.array([0, n]),
        "tmpl_points_obj": np.full((n, 3), fill, np.float32),
        "tmpl_tangents_obj": np.tile(np.float32([1, 0, 0]), (n, 1)),
        "tmpl_far_points_obj": np.full((n, 3), np.nan, np.float32),
        "tmpl_flip_normals_obj": np.zeros((n, 3), np.float32),
        "tmpl_labels": np.array([0, 0, 1, 1, 2, 2], np.int16),
        "tmpl_refine": np.ones(n, np.uint8),
        "finger_mask_bits": np.packbits(np.zeros(WIDTH * HEIGHT, bool)),
    }
    for lv in (2, 1):
        for whole in (False, True):
            index, offsets = search_rows_arrays(lv, whole)
            out[index], out[offsets] = np.arange(n), np.array([0, n])
    assert set(out) == {a.name for a in ARRAYS}
    return out


def make_bundle(path: Path, part_id: str = "testpart", version: int = 1, *, fill: float = 0.0,
                signing_key: bytes | None = None) -> Path:
    return write_bundle(path, manifest(part_id, version), arrays(fill), signing_key=signing_key)


def members(path: Path) -> dict:
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in z.namelist()}


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def zip_members(path: Path, contents: dict, *, sums: bool = True, attrs: dict | None = None) -> Path:
    """A hand-made archive (what write_bundle would never write); SHA256SUMS computed unless told not to."""
    contents = {n: d for n, d in contents.items() if n != "SHA256SUMS" or not sums}
    if sums:
        contents["SHA256SUMS"] = "".join(f"{hashlib.sha256(d).hexdigest()}  {n}\n" for n, d in contents.items()).encode()
    with zipfile.ZipFile(path, "w") as z:
        for name, data in contents.items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (attrs or {}).get(name, stat.S_IFREG | 0o644) << 16
            z.writestr(info, data)
    return path


def repack(src: Path, dst: Path, *, manifest_doc: dict | None = None, set_arrays: dict | None = None,
           drop: tuple = ()) -> Path:
    """``src`` with its manifest replaced, arrays set or members dropped, and fresh checksums."""
    contents = {n: d for n, d in members(src).items() if n not in drop and n != "SHA256SUMS.sig"}
    if manifest_doc is not None:
        contents["manifest.yaml"] = yaml.safe_dump(manifest_doc, sort_keys=False).encode()
    for name, a in (set_arrays or {}).items():
        contents[f"arrays/{name}.npy"] = npy(a)
    return zip_members(dst, contents)


def npy_header(shape: tuple, descr: str = "<f4") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def points_member(n: int) -> tuple[bytes, int]:
    """A (n, 3) float32 .npy as (header, payload bytes) for ``stream_zip``."""
    return npy_header((n, 3)), n * 3 * 4


def stream_zip(path: Path, contents: dict, zeros: dict) -> Path:
    """An archive with ``contents`` (bytes) and members made of a header followed by that many zero bytes
    (``zeros``: name -> (header, count)), streamed so that nobody holds them; checksums honest."""
    sums = []
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name, data in contents.items():
            z.writestr(name, data)
            sums.append(f"{hashlib.sha256(data).hexdigest()}  {name}\n")
        chunk = bytes(2**20)
        for name, (header, count) in zeros.items():
            digest = hashlib.sha256(header)
            with z.open(name, "w", force_zip64=True) as f:
                f.write(header)
                for start in range(0, count, len(chunk)):
                    piece = chunk[: min(len(chunk), count - start)]
                    f.write(piece)
                    digest.update(piece)
            sums.append(f"{digest.hexdigest()}  {name}\n")
        z.writestr("SHA256SUMS", "".join(sums))
    return path


def with_manifest(text: str, good: Path, folder: Path, name: str) -> Path:
    """``good`` with its manifest replaced by ``text`` (fresh checksums)."""
    return zip_members(folder / name, {**members(good), "manifest.yaml": text.encode()})


def billion_laughs(levels: int = 9) -> str:
    """YAML whose last key expands to 9**levels strings through anchors and aliases."""
    return "".join(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}" if i else '"ha"'] * 9) + "]\n" for i in range(levels))


def command_peaks(runs: list[list[str]]) -> tuple[list[dict], float]:
    """Run `pinspect` ``main(argv)`` for each argv, one after another, in one fresh process: per run its exit
    code and seconds, and that process's peak RSS in MB.

    A process's peak RSS starts from its parent's when forked from it (Linux keeps it across exec), so a
    small wrapper starts the commands' process and reads that child's peak.
    """
    commands = ("import json, sys, time\nfrom service.cli import main\nfor argv in json.loads(sys.argv[1]):\n"
                "    t = time.perf_counter(); rc = main(argv)\n"
                "    print(json.dumps({'rc': rc, 's': time.perf_counter() - t}))\n")
    wrapper = ("import resource, subprocess, sys\n"
               "done = subprocess.run([sys.executable, '-c', sys.argv[1], sys.argv[2]], capture_output=True, text=True)\n"
               "sys.stderr.write(done.stderr)\nprint(done.stdout + str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run([sys.executable, "-c", wrapper, commands, json.dumps(runs)], capture_output=True, text=True,
                          env=env, timeout=600)
    lines = done.stdout.splitlines()
    return [json.loads(line) for line in lines if line.startswith("{")], float(lines[-1])


def two_view_manifest(part_id: str = "testpart", version: int = 1) -> dict:
    """``manifest`` with a second view (a camera turned 90 deg about the pins), schema 3."""
    m = manifest(part_id, version)
    side = np.array([[0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 150.0], [0.0, 0.0, 0.0, 1.0]])
    m["views"] = [{"name": "side", "camera_id": "cam0", "camera": dict(m["camera"]), "cam_T_g": side.tolist(),
                   "window": [8, 8, 72, 52], "guard_band_mm": 0.02, "pins": [{"index": p["index"]} for p in m["pins"]]}]
    m["inspection"] = {**m["inspection"], "vector_guard_band_mm": 0.03, "max_tilt_deg": 1.0}
    return m


def two_view_arrays(fill: float = 0.0) -> dict:
    """``arrays`` for both views of ``two_view_manifest``."""
    return {**arrays(fill), **{f"view1_{k}": v for k, v in arrays(fill).items()}}
