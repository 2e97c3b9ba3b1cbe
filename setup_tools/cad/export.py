"""Write a :class:`PartMesh` as STL, PLY, OBJ, GLB or STEP, atomically.

Coordinates are the part's object frame.  STL, PLY and OBJ hold the millimetre
values as they are (those formats carry no unit; :func:`setup_tools.cad.loading.load_cad`
reads them as mm).  GLB is written in metres, as glTF requires.  STEP is an
ISO 10303-21 AP214 file in millimetres with every solid as its own product of a
one-level assembly, so CAD tools and OpenCascade keep the leads apart and show
their names (``'body'``, ``'pin 1'``...).
"""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np

from service.core.atomic_file import atomic_write
from service.core.errors import UserError
from setup_tools.cad.loading import connected_pieces
from setup_tools.cad.mesh import BODY, PartMesh

EXPORT_FORMATS = {".stl": "stl", ".ply": "ply", ".obj": "obj", ".glb": "glb", ".step": "step", ".stp": "step"}


def export_mesh(part: PartMesh, path: str | os.PathLike, *, format: str | None = None) -> Path:
    """Write ``part`` to ``path``; ``format`` (``'stl'``, ``'ply'``, ``'obj'``, ``'glb'``,
    ``'step'``) overrides the extension.  Returns the path written.

    The file appears complete or not at all: it is written to a temporary file in
    the same folder and moved into place.  STL and PLY have no groups; OBJ, GLB
    and STEP keep one object / node / solid per group (``part.face_groups``, or
    the part's connected pieces when it has none).
    """
    path = Path(path)
    fmt = _export_format(path, format)
    if len(part.faces) == 0:
        raise ValueError(f"part {part.name!r} has no faces to export")
    _write_atomic(path, _ENCODERS[fmt](part, path=path))
    return path


def solids(part: PartMesh) -> list[tuple[str, np.ndarray]]:
    """(name, face indices) per solid: one per face group, or per connected piece without groups.

    A solid whose faces are all labelled BODY is ``'body'``, all pin ``k`` is
    ``'pin k'``, anything else ``'solid n'``; repeated names get ``' (2)'``, ...
    """
    groups = part.face_groups if part.face_groups is not None else connected_pieces(part.vertices_mm, part.faces)
    result, seen = [], {}
    for n, group in enumerate(np.unique(groups)):
        index = np.flatnonzero(groups == group)
        labels = np.unique(part.face_labels[index])
        if len(labels) == 1 and labels[0] == BODY:
            name = "body"
        elif len(labels) == 1 and labels[0] > BODY:
            name = f"pin {labels[0]}"
        else:
            name = f"solid {n + 1}"
        seen[name] = seen.get(name, 0) + 1
        result.append((name if seen[name] == 1 else f"{name} ({seen[name]})", index))
    return result


def _export_format(path: Path, format: str | None) -> str:
    if format is not None:
        if format.lower() not in set(EXPORT_FORMATS.values()):
            raise UserError(f"{path}: unknown export format '{format}'; use one of stl, ply, obj, glb, step")
        return format.lower()
    fmt = EXPORT_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise UserError(
            f"{path}: cannot export to '{path.suffix}'; use one of {', '.join(sorted(EXPORT_FORMATS))}"
        )
    return fmt


def _write_atomic(path: Path, data: bytes) -> None:
    """Atomic replace (``service.core.atomic_file``), with file-system errors as one-line user errors."""
    if not path.parent.is_dir():
        raise UserError(f"{path}: folder {path.parent} does not exist")
    try:
        atomic_write(path, data)
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({exc.strerror or exc})") from exc


def _trimesh(part: PartMesh, index: np.ndarray | None = None, *, scale: float = 1.0):
    """A trimesh.Trimesh of the part (or of the faces ``index``), coordinates times ``scale``."""
    import trimesh

    faces = part.faces if index is None else part.faces[index]
    used, inverse = np.unique(faces, return_inverse=True)
    normals = None if part.vertex_normals is None else part.vertex_normals[used]
    return trimesh.Trimesh(
        vertices=part.vertices_mm[used] * scale,
        faces=inverse.reshape(-1, 3),
        vertex_normals=normals,
        process=False,
    )


def _stl(part: PartMesh, *, path: Path) -> bytes:
    return _trimesh(part).export(file_type="stl")


def _ply(part: PartMesh, *, path: Path) -> bytes:
    return _trimesh(part).export(file_type="ply", encoding="binary")


def _glb(part: PartMesh, *, path: Path) -> bytes:
    """One node per solid, in metres (the glTF unit)."""
    import trimesh

    scene = trimesh.Scene()
    for name, index in solids(part):
        scene.add_geometry(_trimesh(part, index, scale=1e-3), node_name=name, geom_name=name)
    return scene.export(file_type="glb")


def _obj(part: PartMesh, *, path: Path) -> bytes:
    """Wavefront OBJ with one ``o`` object per solid; vertex normals when the part has them."""
    out = io.StringIO()
    out.write(f"# {part.name}, millimetres\n")
    for x, y, z in part.vertices_mm:
        out.write(f"v {float(x)!r} {float(y)!r} {float(z)!r}\n")
    if part.vertex_normals is not None:
        for x, y, z in part.vertex_normals:
            out.write(f"vn {float(x)!r} {float(y)!r} {float(z)!r}\n")
    for name, index in solids(part):
        out.write(f"o {name}\n")
        for a, b, c in part.faces[index] + 1:
            if part.vertex_normals is None:
                out.write(f"f {a} {b} {c}\n")
            else:
                out.write(f"f {a}//{a} {b}//{b} {c}//{c}\n")
    return out.getvalue().encode("ascii")


class _Entities:
    """The DATA section of a STEP file being built: ``add`` returns the new instance's ``#id``."""

    def __init__(self):
        self.lines: list[str] = []

    def add(self, text: str) -> str:
        self.lines.append(f"#{len(self.lines) + 1}={text};")
        return f"#{len(self.lines)}"


def _step(part: PartMesh, *, path: Path) -> bytes:
    """ISO 10303-21, AP214 (automotive_design), millimetres.

    Layout: a top product (the part) whose SHAPE_REPRESENTATION places one child
    product per group (:func:`solids`) with an identity transform; each child
    holds a FACETED_BREP_SHAPE_REPRESENTATION with one FACETED_BREP per
    connected piece of the group (a solid is one connected shell), one planar
    FACE_SURFACE with a POLY_LOOP per triangle.  Zero-area triangles are left
    out (they have no plane); a group left without faces is left out too.
    Shells are written as CLOSED_SHELL without checking that the piece is closed.
    Read back, every FACETED_BREP is one face group, so a group of k pieces
    returns as k groups named ``'name [1]'``... (see :func:`setup_tools.cad.loading.read_cad`).
    """
    e = _Entities()
    app = e.add("APPLICATION_CONTEXT('core data for automotive mechanical design processes')")
    e.add(f"APPLICATION_PROTOCOL_DEFINITION('international standard','automotive_design',2000,{app})")
    product_context = e.add(f"PRODUCT_CONTEXT('',{app},'mechanical')")
    definition_context = e.add(f"PRODUCT_DEFINITION_CONTEXT('part definition',{app},'design')")
    mm = e.add("(LENGTH_UNIT() NAMED_UNIT(*) SI_UNIT(.MILLI.,.METRE.))")
    rad = e.add("(NAMED_UNIT(*) PLANE_ANGLE_UNIT() SI_UNIT($,.RADIAN.))")
    sr = e.add("(NAMED_UNIT(*) SI_UNIT($,.STERADIAN.) SOLID_ANGLE_UNIT())")
    accuracy = e.add(
        f"UNCERTAINTY_MEASURE_WITH_UNIT(LENGTH_MEASURE(1.E-06),{mm},'distance_accuracy_value','confusion accuracy')"
    )
    context = e.add(
        f"(GEOMETRIC_REPRESENTATION_CONTEXT(3) GLOBAL_UNCERTAINTY_ASSIGNED_CONTEXT(({accuracy})) "
        f"GLOBAL_UNIT_ASSIGNED_CONTEXT(({mm},{rad},{sr})) REPRESENTATION_CONTEXT('3D','millimetres'))"
    )
    zero = e.add("CARTESIAN_POINT('',(0.,0.,0.))")
    z_axis = e.add("DIRECTION('',(0.,0.,1.))")
    x_axis = e.add("DIRECTION('',(1.,0.,0.))")
    origin = e.add(f"AXIS2_PLACEMENT_3D('',{zero},{z_axis},{x_axis})")

    def product(name: str) -> tuple[str, str]:
        """PRODUCT ... PRODUCT_DEFINITION_SHAPE; returns (product_definition, its shape)."""
        item = e.add(f"PRODUCT({_string(name)},{_string(name)},'',({product_context}))")
        formation = e.add(f"PRODUCT_DEFINITION_FORMATION('','',{item})")
        definition = e.add(f"PRODUCT_DEFINITION('design','',{formation},{definition_context})")
        return definition, e.add(f"PRODUCT_DEFINITION_SHAPE('','',{definition})")

    top_definition, top_shape = product(part.name)
    top_rep = e.add(f"SHAPE_REPRESENTATION({_string(part.name)},({origin}),{context})")
    e.add(f"SHAPE_DEFINITION_REPRESENTATION({top_shape},{top_rep})")

    normals = part.face_normals()
    directions: dict[tuple, str] = {}

    def faceted_brep(name: str, index: np.ndarray) -> str:
        """One FACETED_BREP: a planar FACE_SURFACE bounded by a POLY_LOOP per triangle."""
        points = {v: e.add(f"CARTESIAN_POINT('',({_reals(part.vertices_mm[v])}))") for v in np.unique(part.faces[index])}
        faces = []
        for f in index:
            a, b, c = (points[v] for v in part.faces[f])
            key = tuple(normals[f])
            if key not in directions:
                directions[key] = e.add(f"DIRECTION('',({_reals(normals[f])}))")
            placement = e.add(f"AXIS2_PLACEMENT_3D('',{a},{directions[key]},$)")
            plane = e.add(f"PLANE('',{placement})")
            loop = e.add(f"POLY_LOOP('',({a},{b},{c}))")
            bound = e.add(f"FACE_OUTER_BOUND('',{loop},.T.)")
            faces.append(e.add(f"FACE_SURFACE('',({bound}),{plane},.T.)"))
        shell = e.add(f"CLOSED_SHELL('',({','.join(faces)}))")
        return e.add(f"FACETED_BREP({_string(name)},{shell})")

    for number, (name, index) in enumerate(solids(part), start=1):
        index = index[np.linalg.norm(normals[index], axis=1) > 0]
        if len(index) == 0:
            continue
        pieces = connected_pieces(part.vertices_mm, part.faces[index])
        count = int(pieces.max()) + 1
        breps = [
            faceted_brep(name if count == 1 else f"{name} [{k + 1}]", index[pieces == k]) for k in range(count)
        ]
        rep = e.add(f"FACETED_BREP_SHAPE_REPRESENTATION({_string(name)},({','.join(breps)},{origin}),{context})")
        definition, shape = product(name)
        e.add(f"SHAPE_DEFINITION_REPRESENTATION({shape},{rep})")
        usage = e.add(
            f"NEXT_ASSEMBLY_USAGE_OCCURRENCE('{number}',{_string(name)},'',{top_definition},{definition},$)"
        )
        transform = e.add(f"ITEM_DEFINED_TRANSFORMATION('','',{origin},{origin})")
        relation = e.add(
            f"(REPRESENTATION_RELATIONSHIP('','',{rep},{top_rep}) "
            f"REPRESENTATION_RELATIONSHIP_WITH_TRANSFORMATION({transform}) SHAPE_REPRESENTATION_RELATIONSHIP())"
        )
        usage_shape = e.add(f"PRODUCT_DEFINITION_SHAPE('','',{usage})")
        e.add(f"CONTEXT_DEPENDENT_SHAPE_REPRESENTATION({relation},{usage_shape})")

    stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())
    header = (
        "ISO-10303-21;\nHEADER;\n"
        f"FILE_DESCRIPTION(({_string(part.name + ' faceted solids, mm')}),'2;1');\n"
        f"FILE_NAME({_string(path.name)},'{stamp}',(''),(''),'pinspect','pinspect','');\n"
        "FILE_SCHEMA(('AUTOMOTIVE_DESIGN { 1 0 10303 214 1 1 1 1 }'));\nENDSEC;\nDATA;\n"
    )
    return (header + "\n".join(e.lines) + "\nENDSEC;\nEND-ISO-10303-21;\n").encode("ascii")


def _real(x: float) -> str:
    """A STEP REAL: Python's shortest exact repr with the mandatory decimal point."""
    text = repr(float(x)).upper()
    mantissa, _, exponent = text.partition("E")
    if "." not in mantissa:
        mantissa += "."
    return mantissa + ("E" + exponent if exponent else "")


def _reals(values) -> str:
    return ",".join(_real(x) for x in values)


def _string(text: str) -> str:
    """A STEP string literal: printable ASCII, quotes and backslashes doubled."""
    clean = "".join(ch if " " <= ch <= "~" else "?" for ch in str(text))
    return "'" + clean.replace("\\", "\\\\").replace("'", "''") + "'"


_ENCODERS = {"stl": _stl, "ply": _ply, "obj": _obj, "glb": _glb, "step": _step}
