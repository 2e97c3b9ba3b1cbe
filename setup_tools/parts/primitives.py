"""Closed mesh primitives (mm, object frame) as single-label ``PartMesh`` pieces.

Every primitive is one watertight solid with outward (counter-clockwise seen
from outside) winding once coincident corners are merged.  Vertex normals
are for smooth shading: a vertex is shared by the triangles meeting at it only
where the surface is smooth there, and duplicated across a crease, so a box is
flat-shaded, a cylinder's side is smooth and its caps flat.  A turn sharper
than ``crease_deg`` between neighbouring facets is a crease.

Pieces are built as triangle soups (corner positions and normals) and welded:
corners with equal position and equal normal become one vertex, and
triangles that collapse (the corners of a fan at a cone's apex) are dropped.
"""

from __future__ import annotations

import numpy as np

from service.core import transforms as T
from setup_tools.cad.mesh import METAL, PartMesh
from setup_tools.parts.outlines import signed_area, triangulate

CREASE_DEG = 40.0


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _weld(name: str, corners: np.ndarray, normals: np.ndarray, materials, label: int) -> PartMesh:
    """A piece from a triangle soup: ``corners``, ``normals`` (T, 3, 3); ``materials`` scalar or (T,)."""
    pos = corners.reshape(-1, 3)
    nrm = _unit(normals.reshape(-1, 3))
    _, pos_id = np.unique(np.round(pos, 9) + 0.0, axis=0, return_inverse=True)  # + 0.0: no -0.0 keys
    pos_id = pos_id.reshape(-1, 3)
    keep = (pos_id[:, 0] != pos_id[:, 1]) & (pos_id[:, 1] != pos_id[:, 2]) & (pos_id[:, 0] != pos_id[:, 2])
    key = np.round(np.hstack([pos, nrm]), 9) + 0.0
    _, first, vid = np.unique(key, axis=0, return_index=True, return_inverse=True)
    faces = vid.reshape(-1, 3)[keep]
    mats = np.broadcast_to(np.asarray(materials, dtype=np.uint8), (len(corners),))[keep]
    return PartMesh(
        name=name,
        vertices_mm=pos[first],
        faces=faces,
        face_labels=np.full(len(faces), label),
        face_materials=mats,
        vertex_normals=nrm[first],
    )


def _turn_rad(d_prev: np.ndarray, d_next: np.ndarray) -> np.ndarray:
    """Angle between consecutive unit edge directions (..., 2)."""
    return np.arccos(np.clip(np.sum(d_prev * d_next, axis=-1), -1.0, 1.0))


def _revolve(rz: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """(K, M, 3): each (r, z) of ``rz`` (K, 2) turned to the M unit directions of ``ring`` (M, 2)."""
    z = np.broadcast_to(rz[:, None, 1:], (len(rz), len(ring), 1))
    return np.concatenate([rz[:, None, :1] * ring[None], z], axis=2)


def lathe(
    profile_rz,
    *,
    segments: int,
    material,
    label: int,
    center=(0.0, 0.0),
    phase_deg: float = 0.0,
    crease_deg: float = CREASE_DEG,
    name: str = "lathe",
) -> PartMesh:
    """The surface swept by a profile turning about the vertical axis through ``center`` (x, y).

    ``profile_rz`` is (K, 2) points (radius >= 0, z), walked so that the solid
    lies on its left in the (r, z) half-plane (counter-clockwise); a profile
    that starts and ends on the axis (r = 0) gives a closed solid.
    ``material`` is one material or one per profile edge (K - 1).  The ring of
    ``segments`` corners starts at ``phase_deg`` from +x: with an even count,
    the corners at 0 and 180 deg make the x extent exactly 2 r.
    """
    p = np.asarray(profile_rz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2 or np.any(p[:, 0] < 0) or segments < 3:
        raise ValueError(f"lathe needs a (K >= 2, 2) profile, r >= 0, segments >= 3; got {p.shape}, {segments}")
    crease = np.radians(crease_deg)
    d = _unit(np.diff(p, axis=0))  # (E, 2) edge directions
    n = np.column_stack([d[:, 1], -d[:, 0]])  # outward (right-hand) edge normals
    smooth = _turn_rad(d[:-1], d[1:]) < crease  # at the interior profile points
    blend = _unit(n[:-1] + n[1:])
    n_start, n_end = n.copy(), n.copy()  # per edge, the normal at its start and end point
    n_start[1:][smooth] = blend[smooth]
    n_end[:-1][smooth] = blend[smooth]
    for normals, j, e in ((n_start, 0, 0), (n_end, -1, -1)):  # a smooth axis end is flat there
        if p[j, 0] == 0 and abs(n[e, 0]) < np.sin(crease):
            normals[e] = (0.0, np.sign(n[e, 1]))

    t = np.radians(phase_deg) + np.arange(segments + 1) * (2 * np.pi / segments)
    ring = np.column_stack([np.cos(t), np.sin(t)])
    ring[-1] = ring[0]  # (N + 1, 2): the seam closes exactly
    grid = _revolve(p, ring)
    grid[..., :2] += np.asarray(center, dtype=np.float64)
    a0, a1, b0, b1 = grid[:-1, :-1], grid[:-1, 1:], grid[1:, :-1], grid[1:, 1:]  # (E, N, 3) quad corners
    if 2 * np.pi / segments < crease:  # smooth around
        ns, ne = _revolve(n_start, ring), _revolve(n_end, ring)
        na0, na1, nb0, nb1 = ns[:, :-1], ns[:, 1:], ne[:, :-1], ne[:, 1:]
    else:  # faceted: one normal per quad (diagonals of a planar quad; also right for fans)
        na0 = na1 = nb0 = nb1 = np.cross(b1 - a0, b0 - a1)
    corners = np.concatenate([np.stack([a0, a1, b1], 2), np.stack([a0, b1, b0], 2)], axis=1)
    normals = np.concatenate([np.stack([na0, na1, nb1], 2), np.stack([na0, nb1, nb0], 2)], axis=1)
    mats = np.broadcast_to(np.asarray(material, dtype=np.uint8).reshape(-1, 1), (len(d), 2 * segments))
    return _weld(name, corners.reshape(-1, 3, 3), normals.reshape(-1, 3, 3), mats.reshape(-1), label)


def extrusion(
    outline,
    *,
    z0: float,
    z1: float,
    material: int,
    label: int,
    holes=(),
    crease_deg: float = CREASE_DEG,
    name: str = "extrusion",
) -> PartMesh:
    """A counter-clockwise (N, 2) outline in the xy plane, minus ``holes``, extruded from ``z0`` up to ``z1``."""
    if not z1 > z0:
        raise ValueError(f"extrusion needs z1 > z0, got {z0}, {z1}")
    outline = np.asarray(outline, dtype=np.float64)
    holes = [np.asarray(h, dtype=np.float64) for h in holes]
    loops = [outline] + [h if signed_area(h) < 0 else h[::-1] for h in holes]  # material on the left
    corners, normals = [], []
    for q in loops:
        d = _unit(np.roll(q, -1, axis=0) - q)  # edge i runs from corner i to corner i + 1
        n = np.column_stack([d[:, 1], -d[:, 0]])
        smooth = _turn_rad(np.roll(d, 1, axis=0), d) < np.radians(crease_deg)  # at corner i
        blend = _unit(np.roll(n, 1, axis=0) + n)
        n_start = np.where(smooth[:, None], blend, n)
        n_end = np.where(np.roll(smooth, -1)[:, None], np.roll(blend, -1, axis=0), n)
        lo, hi = np.column_stack([q, np.full(len(q), z0)]), np.column_stack([q, np.full(len(q), z1)])
        lo1, hi1 = np.roll(lo, -1, axis=0), np.roll(hi, -1, axis=0)
        s3, e3 = np.column_stack([n_start, np.zeros(len(q))]), np.column_stack([n_end, np.zeros(len(q))])
        corners += [np.stack([lo, lo1, hi1], 1), np.stack([lo, hi1, hi], 1)]
        normals += [np.stack([s3, e3, e3], 1), np.stack([s3, e3, s3], 1)]
    tri = triangulate(outline, holes)
    pts = np.concatenate([outline] + holes)[tri]  # (T, 3, 2)
    for z, up in ((z1, 1.0), (z0, -1.0)):
        cap = np.concatenate([pts, np.full(pts.shape[:2] + (1,), z)], axis=2)
        corners.append(cap if up > 0 else cap[:, ::-1])
        normals.append(np.broadcast_to((0.0, 0.0, up), cap.shape))
    return _weld(name, np.concatenate(corners), np.concatenate(normals), material, label)


def box(lo, hi, *, material: int, label: int) -> PartMesh:
    """Axis-aligned box between corners ``lo`` and ``hi`` (3,), flat-shaded."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if not np.all(hi > lo):
        raise ValueError(f"box needs hi > lo, got lo={lo.tolist()}, hi={hi.tolist()}")
    rect = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    return extrusion(rect, z0=lo[2], z1=hi[2], material=material, label=label, name="box")


def cylinder(
    radius: float,
    *,
    z0: float,
    z1: float,
    material: int,
    label: int,
    center=(0.0, 0.0),
    segments: int = 32,
    capped: bool = True,
) -> PartMesh:
    """Vertical cylinder from ``z0`` up to ``z1``; uncapped it is an open tube (not watertight)."""
    side = [(radius, z0), (radius, z1)]
    profile = [(0.0, z0)] + side + [(0.0, z1)] if capped else side
    return lathe(profile, segments=segments, material=material, label=label, center=center, name="cylinder")


def frustum(
    r0: float,
    r1: float,
    *,
    z0: float,
    z1: float,
    material: int,
    label: int,
    center=(0.0, 0.0),
    segments: int = 32,
    phase_deg: float = 0.0,
) -> PartMesh:
    """Truncated cone, radius ``r0`` at ``z0`` to ``r1`` at ``z1``; either radius 0 makes a cone.

    Few segments give a pyramid frustum (4 at 45 deg: a square one, side ``r * sqrt(2)``).
    """
    profile = [(0.0, z0)] + [(r, z) for r, z in ((r0, z0), (r1, z1)) if r > 0] + [(0.0, z1)]
    return lathe(
        profile, segments=segments, material=material, label=label, center=center, phase_deg=phase_deg, name="frustum"
    )


def dome(
    radius: float,
    *,
    z0: float,
    z1: float,
    material: int,
    label: int,
    center=(0.0, 0.0),
    segments: int = 32,
    rings: int = 8,
) -> PartMesh:
    """A round-topped cylinder (the LED lens, a male D-Sub contact): flat bottom at ``z0``, straight wall,
    hemispherical cap of ``rings`` steps topping out at ``z1``; ``z1 - z0 == radius`` is a plain hemisphere.
    """
    wall = z1 - z0 - radius
    if wall < -1e-12:
        raise ValueError(f"dome needs z1 - z0 >= radius, got {z1 - z0} < {radius}")
    t = np.linspace(0.0, np.pi / 2, rings + 1)
    cap = np.column_stack([radius * np.cos(t), z1 - radius + radius * np.sin(t)])
    profile = np.concatenate([[(0.0, z0), (radius, z0)], cap[1:] if wall <= 1e-12 else cap])
    profile[-1, 0] = 0.0
    return lathe(profile, segments=segments, material=material, label=label, center=center, name="dome")


def plate_xz(
    outline_xz, *, y0: float, y1: float, material: int, label: int, holes=(), crease_deg: float = CREASE_DEG
) -> PartMesh:
    """An outline drawn in the xz plane ((N, 2) points (x, z), counter-clockwise seen from -y), ``y0 .. y1`` thick."""
    flat = extrusion(
        outline_xz, z0=-y1, z1=-y0, material=material, label=label, holes=holes, crease_deg=crease_deg, name="plate"
    )
    return flat.transformed(T.rot_x(np.pi / 2))  # local (x, y, z) -> (x, -z, y)


def square_lead(*, base, length: float, side: float, label: int, material: int = METAL) -> PartMesh:
    """A square-section lead hanging from ``base`` (3,) down along -z."""
    b = np.asarray(base, dtype=np.float64)
    h = side / 2
    return box(b + (-h, -h, -length), b + (h, h, 0.0), material=material, label=label)


def round_lead(
    *, base, length: float, diameter: float, label: int, segments: int = 12, material: int = METAL
) -> PartMesh:
    """A round lead hanging from ``base`` (3,) down along -z."""
    b = np.asarray(base, dtype=np.float64)
    return cylinder(
        diameter / 2, z0=b[2] - length, z1=b[2], center=b[:2], segments=segments, material=material, label=label
    )


def stamped_lead(
    *,
    base,
    length: float,
    width: float,
    thickness: float,
    shoulder_width: float,
    shoulder_length: float,
    label: int,
    material: int = METAL,
) -> PartMesh:
    """A flat lead stamped from sheet (IC legs, TO-220): wide shoulder under ``base``, 45-degree taper, narrow tail.

    The blade lies in the xz plane (``width`` along x, ``thickness`` along y),
    hanging from ``base`` (3,) down along -z for ``length``.
    """
    if not (shoulder_width > width and shoulder_length + (shoulder_width - width) / 2 < length):
        raise ValueError(
            f"stamped_lead: shoulder {shoulder_width} x {shoulder_length} does not fit a {width} x {length} lead"
        )
    b = np.asarray(base, dtype=np.float64)
    w, s = width / 2, shoulder_width / 2
    neck = -shoulder_length - (s - w)
    half = np.array([(w, -length), (w, neck), (s, -shoulder_length), (s, 0.0)])
    outline = np.concatenate([half, half[::-1] * (-1.0, 1.0)]) + (b[0], b[2])
    return plate_xz(outline, y0=b[1] - thickness / 2, y1=b[1] + thickness / 2, material=material, label=label)

