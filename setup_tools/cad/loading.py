"""Load a CAD or mesh file into a :class:`PartMesh` in millimetres.

STEP goes through cascadio (OpenCascade), which applies the STEP file's own
length unit and writes a glTF binary in metres; every other format is read by
trimesh.  The result is one PartMesh: triangles in mm in the file's frame
(scene-graph transforms applied), every face UNLABELLED and PLASTIC, and
``face_groups`` naming the solid or scene geometry each face came from, which
pin segmentation relies on.

Units, in order of precedence:

1. an explicit ``units`` argument (``'m'``, ``'mm'``, ``'in'``) - it wins over
   what a mesh file states, because glTF's metres are only a convention that
   many exporters ignore (a contradiction is logged as a warning);
2. what the file states: STEP always (its own unit, applied by OpenCascade),
   glTF/GLB (metres by the specification, or a trimesh ``units`` extra);
3. otherwise the geometry (STL, PLY and OBJ state nothing): mm, inches or
   metres, whichever gives the part leads as wide as real ones
   (``part_frame.units_from_geometry``), else millimetres.

STEP is the exception to rule 1: OpenCascade has already applied the file's
unit before we see a coordinate, so an explicit ``units`` for a STEP file is
refused with a :class:`UserError` rather than silently ignored.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import re
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from service.core.errors import UserError
from setup_tools.cad.mesh import PLASTIC, UNLABELLED, PartMesh

log = logging.getLogger(__name__)

# File extension -> format name.
FORMATS = {
    ".step": "step",
    ".stp": "step",
    ".stl": "stl",
    ".ply": "ply",
    ".obj": "obj",
    ".glb": "glb",
    ".gltf": "gltf",
}

# Millimetres per unit for the ``units`` argument.
UNITS_MM = {"m": 1000.0, "mm": 1.0, "in": 25.4}

# A triangle whose doubled area is below this fraction of the squared bounding-box
# diagonal counts as zero-area: it is floating-point noise, not geometry.
_ZERO_AREA_REL = 1e-12


@dataclass(frozen=True)
class CadLoad:
    """What :func:`read_cad` found.

    part : the mesh in mm
    units : the unit of the coordinates as read (``'mm'``, ``'m'``, ``'meters'``...); for
        STEP ``'meters'``, cascadio's output with the STEP file's own unit already applied
    mm_per_unit : the scale applied to them
    units_source : ``'argument'``, ``'file'``, ``'geometry'`` or ``'default'`` - which rule decided
    group_names : one name per face group (scene node / solid name; ``'name [k]'`` when
        one STEP product holds several solids), empty when ``part.face_groups`` is None
    """

    part: PartMesh
    units: str
    mm_per_unit: float
    units_source: str
    group_names: tuple[str, ...]


def load_cad(path: str | os.PathLike, *, units: str | None = None) -> PartMesh:
    """The file at ``path`` as a PartMesh in mm (see :func:`read_cad`); logs how units were decided."""
    loaded = read_cad(path, units=units)
    log.info(
        "%s: units %s (from %s), %d triangles, %s",
        path,
        loaded.units,
        loaded.units_source,
        len(loaded.part.faces),
        f"{len(loaded.group_names)} groups" if loaded.group_names else "no groups",
    )
    return loaded.part


def read_cad(path: str | os.PathLike, *, units: str | None = None) -> CadLoad:
    """Load ``path`` (STEP/STP, STL, PLY, OBJ, GLB/GLTF) into mm, with where its units came from.

    Zero-area triangles and unreferenced vertices are removed; ``face_groups`` stays
    aligned.  Groups: every STEP solid is its own group, named after its product
    (cascadio merges the solids of one STEP product into one mesh, so they are
    recovered as its connected pieces, ``'name [1]'``, ``'name [2]'``...); for mesh
    formats every scene-geometry instance is a group, and a file holding a single
    mesh (any STL or PLY) has ``face_groups`` None.
    ``vertex_normals`` are kept where the file provides them for every piece.

    Raises :class:`UserError` (one line naming the file) for a missing file, an
    unsupported extension, unknown units, content that cannot be read, no
    triangles, only zero-area triangles, and non-finite coordinates.
    """
    path = Path(path)
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise UserError(
            f"{path}: unsupported file type '{path.suffix}'; use one of {', '.join(sorted(FORMATS))}"
        )
    if units is not None and units not in UNITS_MM:
        raise UserError(f"{path}: unknown units '{units}'; use one of {', '.join(UNITS_MM)}")
    if fmt == "step" and units is not None:
        raise UserError(
            f"{path}: a STEP file states its own units (OpenCascade applies them); "
            "drop the units option, it is for mesh files"
        )
    if not path.exists():
        raise UserError(f"{path}: no such file")
    if not path.is_file():
        raise UserError(f"{path}: not a file")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({_one_line(exc)})") from exc
    if size == 0:
        raise UserError(f"{path}: the file is empty (0 bytes)")

    scene, order = _read_step(path) if fmt == "step" else _read_mesh(path, fmt)
    pieces = _scene_pieces(scene, order, path, split_solids=fmt == "step")
    if not pieces:
        raise UserError(f"{path}: contains no triangles (empty, or not a valid {fmt.upper()} file)")

    stated = _stated_units(scene)
    if units is not None:
        unit_name, mm_per_unit, source = units, UNITS_MM[units], "argument"
        if any(mm != mm_per_unit for mm in stated.values()):
            log.warning("%s: the file states %s, using units=%r as given", path, ", ".join(stated), units)
    elif len(stated) > 1:
        raise UserError(f"{path}: geometry in mixed units ({', '.join(sorted(stated))}); give the units")
    elif stated:
        ((unit_name, mm_per_unit),) = stated.items()
        if mm_per_unit is None:
            raise UserError(f"{path}: the file states unknown units '{unit_name}'; give the units")
        source = "file"
    else:
        unit_name, mm_per_unit, source = "mm", 1.0, "default"

    part, names = _assemble(path, pieces, mm_per_unit=mm_per_unit, grouped=fmt == "step" or len(pieces) > 1)
    if source == "default":
        from setup_tools.segmentation.part_frame import units_from_geometry

        unit_name = units_from_geometry(part)
        if unit_name is None:
            unit_name = "mm"
            log.info("%s: the file states no units and its leads do not tell them, assuming mm", path)
        else:
            source = "geometry"
            log.info("%s: the file states no units; its leads' widths say %s", path, unit_name)
        if unit_name != "mm":
            mm_per_unit = UNITS_MM[unit_name]
            part = replace(part, vertices_mm=part.vertices_mm * mm_per_unit)
    return CadLoad(part, unit_name, mm_per_unit, source, names)


def connected_pieces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) int piece index per face: faces sharing a vertex position form one piece.

    Positions are compared exactly, so duplicated vertices (split for normals or
    per CAD face) still connect.  Pieces are numbered in order of their first face.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return np.zeros(0, dtype=np.int64)
    _, position_id = np.unique(vertices, axis=0, return_inverse=True)
    f = position_id.reshape(-1)[faces]
    n = int(f.max()) + 1
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    face_component = component[f[:, 0]]
    _, first_face, inverse = np.unique(face_component, return_index=True, return_inverse=True)
    rank = np.empty(len(first_face), dtype=np.int64)
    rank[np.argsort(first_face)] = np.arange(len(first_face))
    return rank[inverse.reshape(-1)]


def _read_step(path: Path):
    """STEP -> cascadio GLB (metres, STEP unit applied) -> (trimesh Scene, geometry names in order)."""
    import cascadio

    data = _read_bytes(path)
    with _native_output() as native:
        glb = cascadio.load(data, file_type="step")
    if not glb:
        detail = _occt_message(native.getvalue())
        raise UserError(f"{path}: not a readable STEP file ({detail})")
    scene = _parse(path, "glb", io.BytesIO(glb))
    return scene, list(scene.geometry)


def _read_mesh(path: Path, fmt: str):
    """A mesh file as (trimesh Scene, geometry names in file order), unprocessed: we check
    and clean it ourselves.

    Text STL and OBJ that are not UTF-8 (Latin-1 names and comments from older
    CAD) are re-encoded first: trimesh would otherwise need the optional
    charset_normalizer to guess their encoding.
    """
    if fmt == "obj":
        text = _utf8(_read_bytes(path))
        scene = _parse(path, fmt, io.BytesIO(text), split_objects=True, skip_materials=True)
        return scene, _in_obj_order(text.decode("utf-8"), list(scene.geometry))
    if fmt == "stl":
        data = _read_bytes(path)
        scene = _parse(path, fmt, io.BytesIO(data if _is_binary_stl(data) else _utf8(data)))
    else:
        scene = _parse(path, fmt, str(path))
    return scene, list(scene.geometry)


def _is_binary_stl(data: bytes) -> bool:
    """The binary layout exactly: 80-byte header, uint32 count, 50 bytes per triangle."""
    return len(data) >= 84 and len(data) == 84 + 50 * int.from_bytes(data[80:84], "little")


def _utf8(data: bytes) -> bytes:
    """Text bytes as UTF-8, read as Latin-1 (which accepts any byte) when they are not."""
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")
    return data


def _parse(path: Path, fmt: str, source, **options):
    """trimesh.load_scene, with any parser failure turned into a UserError.

    Parsers fail on bad bytes with whatever exception they meet (ValueError,
    IndexError, KeyError, OSError...), so every exception from the parse call is
    converted; the traceback is logged at debug level, not dropped.
    """
    import trimesh

    try:
        return trimesh.load_scene(source, file_type=fmt, process=False, **options)
    except Exception as exc:
        log.debug("%s: parser failed", path, exc_info=True)
        raise UserError(
            f"{path}: cannot read as {fmt.upper()} ({type(exc).__name__}: {_one_line(exc)})"
        ) from exc


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({_one_line(exc)})") from exc


def _in_obj_order(text: str, names: list) -> list:
    """Geometry names sorted as their ``o`` lines come in the OBJ (trimesh hands them over
    reversed); names without one keep trimesh's order, after the rest."""
    in_file = {}
    for name in re.findall(r"^o[ \t]+(.*?)[ \t\r]*$", text, flags=re.M):
        in_file.setdefault(name, len(in_file))
    fallback = {name: len(in_file) + i for i, name in enumerate(names)}
    return sorted(names, key=lambda name: in_file.get(name, fallback[name]))


def _scene_pieces(scene, order: list, path: Path, *, split_solids: bool) -> list:
    """(name, vertices, faces, vertex_normals | None) per triangle-mesh instance, transforms applied.

    Instances come in the geometry ``order`` given; with ``split_solids`` each
    instance is further cut into its connected pieces (one per STEP solid).
    """
    import trimesh

    pieces = []
    geometry_nodes = scene.graph.geometry_nodes
    for geom_name in order:
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        vertices = np.asarray(geom.vertices, dtype=np.float64)
        if not np.isfinite(vertices).all():
            bad = int((~np.isfinite(vertices).all(axis=1)).sum())
            raise UserError(f"{path}: {bad} vertices with NaN or infinite coordinates")
        faces = np.asarray(geom.faces, dtype=np.int64)
        # trimesh keeps normals it read from the file in the cache; computed ones are not there yet.
        normals = np.asarray(geom.vertex_normals, dtype=np.float64) if "vertex_normals" in geom._cache else None
        if normals is not None and not np.isfinite(normals).all():
            log.info("%s: ignoring non-finite vertex normals of %s", path, geom_name)
            normals = None
        for node in geometry_nodes.get(geom_name, []):
            matrix, _ = scene.graph.get(node)
            v, f, n = _transformed(vertices, faces, normals, np.asarray(matrix, dtype=np.float64))
            if not split_solids:
                pieces.append((str(node), v, f, n))
                continue
            labels = connected_pieces(v, f)
            count = int(labels.max()) + 1
            for k in range(count):
                name = str(node) if count == 1 else f"{node} [{k + 1}]"
                pieces.append((name, v, f[labels == k], n))
    return pieces


def _transformed(vertices, faces, normals, matrix):
    """Apply a 4x4 scene transform; normals by the inverse transpose (pseudo-inverse, as a
    node may scale an axis to zero), winding kept outward under a mirror."""
    linear = matrix[:3, :3]
    v = vertices @ linear.T + matrix[:3, 3]
    n = None
    if normals is not None:
        n = normals @ np.linalg.pinv(linear)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    f = faces[:, ::-1] if np.linalg.det(linear) < 0 else faces
    return v, f, n


def _stated_units(scene) -> dict:
    """{unit name: mm per unit, or None when trimesh does not know the name} over the
    geometry's ``units`` metadata (glTF: 'meters' unless an extra says otherwise)."""
    import trimesh

    stated = {}
    for name in {str(g.metadata["units"]) for g in scene.geometry.values() if g.metadata.get("units")}:
        try:
            stated[name] = float(trimesh.units.unit_conversion(name, "mm"))
        except ValueError:
            stated[name] = None
    return stated


def _assemble(path: Path, pieces: list, *, mm_per_unit: float, grouped: bool):
    """(PartMesh, group names): pieces concatenated and scaled to mm, identical vertices
    merged, zero-area faces dropped, groups renumbered over the pieces that kept faces."""
    offsets = np.cumsum([0] + [len(v) for _, v, _, _ in pieces[:-1]])
    vertices = np.concatenate([v for _, v, _, _ in pieces]) * mm_per_unit
    faces = np.concatenate([f + o for (_, _, f, _), o in zip(pieces, offsets)])
    groups = np.concatenate([np.full(len(f), k) for k, (_, _, f, _) in enumerate(pieces)])
    normals = None
    if all(n is not None for _, _, _, n in pieces):
        normals = np.concatenate([n for _, _, _, n in pieces])

    # Merge vertices equal in position (and normal): STL and friends repeat them per triangle.
    key = vertices if normals is None else np.hstack([vertices, normals])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    vertices = vertices[first]
    normals = None if normals is None else normals[first]

    a, b, c = (vertices[faces[:, i]] for i in range(3))
    doubled_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    corners = vertices[faces.reshape(-1)]
    diagonal = np.linalg.norm(corners.max(axis=0) - corners.min(axis=0))
    keep = doubled_area > _ZERO_AREA_REL * diagonal**2
    if not keep.any():
        raise UserError(f"{path}: all {len(faces)} triangles have zero area (degenerate mesh)")
    if not keep.all():
        log.info("%s: dropped %d zero-area triangles", path, int((~keep).sum()))
    faces, groups = faces[keep], groups[keep]

    used, inverse = np.unique(faces, return_inverse=True)
    kept_groups, group_ids = np.unique(groups, return_inverse=True)
    part = PartMesh(
        name=path.stem,
        vertices_mm=vertices[used],
        faces=inverse.reshape(-1, 3),
        face_labels=np.full(len(faces), UNLABELLED),
        face_materials=np.full(len(faces), PLASTIC),
        vertex_normals=None if normals is None else normals[used],
        face_groups=group_ids.reshape(-1) if grouped else None,
    )
    names = tuple(pieces[k][0] for k in kept_groups) if grouped else ()
    return part, names


@contextlib.contextmanager
def _native_output():
    """Capture what OpenCascade prints on file descriptors 1 and 2 (it bypasses sys.stdout).

    Yields a StringIO filled with the captured text once the block ends, so the
    CLI shows a one-line error instead of OpenCascade's console chatter.
    """
    captured = io.StringIO()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile(mode="w+b") as sink:
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield captured
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            captured.write(sink.read().decode("utf-8", "replace"))


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _occt_message(text: str) -> str:
    """The most telling line of OpenCascade's output, without colour codes and stars."""
    lines = [_ANSI.sub("", line).strip(" *") for line in text.splitlines()]
    lines = [line for line in lines if line]
    for line in lines:
        if "ERR" in line:
            return _one_line(line.replace("ERR StepFile :", "").strip())
    return _one_line(lines[0]) if lines else "OpenCascade found no shapes"


def _one_line(value) -> str:
    """Text squeezed onto one short line, for UserError messages."""
    text = " ".join(str(value).split())
    return text if len(text) <= 200 else text[:197] + "..."
