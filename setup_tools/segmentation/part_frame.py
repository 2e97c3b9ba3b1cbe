"""The part's own frame, found from its geometry: the leads' common axis and the seating plane.

The pin network works in the KiCad frame (board plane z = 0, leads along -z,
``sampling``); a vendor file comes in any placement, centring or turn.  So the
mesh is moved into a canonical frame decided by the geometry alone - any rigid
placement of the same part lands in the same frame - segmented there, and the
result moved back:

1. candidate axes: the three main directions of the face normals (the body's
   faces and the leads' sides, by area) and the eigenvectors of the normal
   tensor (a cylindrical body's axis), both signs;
2. for each candidate ``d`` (leads pointing along ``d``) the surface points are
   cut into slabs ``SLAB_MM`` thick across ``d``, from the far end; in each slab
   the points closer than ``GAP_MM`` are one cross-section.  Leads are the
   slabs whose cross-sections all fit in a ``SECTION_MAX_MM`` square; the
   first slab holding a wider one is the body, and its lowest point is the
   **seating plane** (where the body ends and the leads begin).  An end is a
   lead end when it holds narrow cross-sections for at least ``MIN_LEAD_MM``;
3. of the ends with (nearly: 80 %) the most leads the shorter one wins: between
   a pin header's tails and its mating posts the board side (tails are cut 2-4
   mm below the board, posts stand ~6 mm);
4. the axis is refined from the leads' own side faces (their normals are
   square to it), and the frame's x from the main normal direction across it.

Where the geometry shows no lead end the file's own frame is kept, and
``segment_part`` says what to give if no pins are found there
(``--insertion-axis``, ``--seating-z``).

An SMD part has no through-hole leads, but an SMD pin header's mating posts
look like a lead end, its only one; ``not_through_hole`` tells them apart by
what stands at the far side (the SMD part's board side): flat contacts
sticking out sideways there, ``PAD_MAX_MM`` at most, in a layer
``PAD_LAYER_MM`` thin at the far side (a lead end along a direction square to
the leads).  Leads shorter than ``THT_MIN_LEAD_MM`` (an SMD socket's pads seen
from the side) pass through no board either.  Over the KiCad split the two
tests pick out every SMD model whose posts or pads were taken for leads and
no through-hole model (``benchmarks/bench_segmentation.py --placements``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from service.core.errors import UserError
from setup_tools.segmentation.leads import fits_square

# Real leads are 0.4-1.2 mm wide (the coarse widths of ``lead_end`` read a little low); parts 3-300 mm.
LEAD_WIDTHS_MM = (0.25, 1.6)
PART_EXTENT_MM = (3.0, 300.0)
# A cross-section this wide is body, not lead: under the label rule's 2.5 mm (a 2.5 mm thin resistor body
# standing upright is no lead), above every real lead (0.4-1.2 mm) and most blades.
SECTION_MAX_MM = 2.0
SLAB_MM = 0.5
GAP_MM = 0.35
MIN_LEAD_MM = 1.0
JOIN_MM = 1.0  # under the finest lead pitch (1.27 mm)
SCAN_MM = 60.0  # leads are looked for this far from the far end at most
POINTS_PER_MM2 = 15.0
MAX_POINTS = 80_000
# An SMD part's contacts (``not_through_hole``): pads stick out of the body 1.0-1.2 mm in the KiCad models, their
# cross-sections 0.2-0.4 mm below the far side (a through-hole part's sideways posts: 4-6 mm long, 2.5-3 mm below it);
# a through-hole lead sticks out 1.5 mm at least (KiCad trims them 1.5-4 mm below the board), an SMD socket's pad 1.0 mm.
PAD_MAX_MM = 2.0
PAD_LAYER_MM = 0.6
THT_MIN_LEAD_MM = 1.2
_MODE_DEG = 5.0
_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
HINT = ("give the direction the leads point in the file's frame (e.g. --insertion-axis -z or --insertion-axis 0,0,-1) "
        "and, if needed, the seating plane's height along the opposite direction (--seating-z, mm)")


@dataclass(frozen=True)
class LeadEnd:
    """The leads at one end of the part along ``axis`` (object frame, unit, base -> tip).

    seating_mm : the seating plane's height along -axis (the body's lowest point there)
    length_mm : from the seating plane to the farthest tip
    positions_mm : (L, 2) lead centres across the axis (in ``basis``), one per lead
    widths_mm : (L,) each lead's narrowest cross-section width (coarse: from sampled points)
    sections_mm : (K, 3) the centres of the leads' cross-sections, object frame (where leads are)
    """

    axis: np.ndarray
    seating_mm: float
    length_mm: float
    positions_mm: np.ndarray
    widths_mm: np.ndarray
    sections_mm: np.ndarray

    @property
    def lead_count(self) -> int:
        return len(self.positions_mm)


@dataclass(frozen=True)
class PartFrame:
    """net_T_obj : 4x4 float64, the object frame -> the network's frame (leads along -z, seating plane z = 0).
    source : 'geometry', 'given' (``--insertion-axis``) or 'file' (no leads found: the file's frame as it is);
    leads : the lead end found (None where there is none)."""

    net_T_obj: np.ndarray
    source: str
    leads: LeadEnd | None = None
    not_through_hole: str = ""  # why the leads found are an SMD part's contacts, not through-hole leads

    @property
    def axis(self) -> np.ndarray:
        """(3,) the leads' direction in the object frame."""
        return -self.net_T_obj[2, :3]


def parse_axis(text: str) -> np.ndarray:
    """(3,) unit vector from ``-z`` / ``+x`` ... or ``x,y,z``; UserError otherwise."""
    key = text.strip().lower()
    key = key if key[:1] in "+-" else "+" + key
    if key in _AXES:
        return np.array(_AXES[key], dtype=np.float64)
    try:
        v = np.array([float(x) for x in text.split(",")], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise UserError(f"--insertion-axis {text!r}: give one of {', '.join(_AXES)} or three numbers 'x,y,z'")
    return v / np.linalg.norm(v)


def surface_points(part, *, seed: int = 0):
    """(points (N, 3), normals (N, 3)) area-weighted on ``part``, ``POINTS_PER_MM2`` of surface (bounded);
    the same faces and draws for any rigid placement of the same mesh."""
    from setup_tools.segmentation.sampling import sample_surface

    tri = part.vertices_mm[part.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    count = int(np.clip(area * POINTS_PER_MM2, 2_000, MAX_POINTS))  # a fixed density: the pairs of lead_end stay few
    points, normals, _ = sample_surface(part.vertices_mm, part.faces, count, rng=np.random.default_rng(seed))
    return points, normals


def part_frame(part, *, insertion_axis: np.ndarray | None = None, seating_mm: float | None = None) -> PartFrame:
    """The canonical frame of ``part`` (object frame, mm; see the module docstring).

    ``insertion_axis``: (3,) the leads' direction in the object frame, given; ``seating_mm``: the seating
    plane's height along -axis, given.  UserError (one line, what to give) for a given axis along which
    no seating plane shows.
    """
    points, normals = surface_points(part)
    if insertion_axis is not None:
        axis = np.asarray(insertion_axis, dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        end = lead_end(points, axis)
        source = "given"
    else:
        end = _best_end(points, normals)
        if end is None:  # no leads to go by: the file's own frame, as KiCad draws parts (segment_part says so)
            return PartFrame(np.eye(4), "file")
        axis = end.axis
        source = "geometry"
    if seating_mm is None:
        if end is None:
            raise UserError(f"{part.name}: no seating plane found along the given axis (no body wider than a lead "
                            f"past the leads); give --seating-z")
        seating_mm = end.seating_mm
    up = -axis
    e1 = _across(normals, up)
    net_T_obj = np.eye(4)
    net_T_obj[:3, :3] = np.stack([e1, np.cross(up, e1), up])
    across = part.vertices_mm @ net_T_obj[:2, :3].T
    net_T_obj[:2, 3] = -(across.min(axis=0) + across.max(axis=0)) / 2  # x-y centred on the part, as the net sees it
    net_T_obj[2, 3] = -seating_mm
    return PartFrame(net_T_obj, source, end, not_through_hole(points, normals, end) if source == "geometry" else "")


def not_through_hole(points: np.ndarray, normals: np.ndarray, end: LeadEnd) -> str:
    """Why the lead end ``end`` of the part sampled as ``points`` / ``normals`` (object frame) is an SMD part's
    contacts rather than through-hole leads (see the module docstring), or ''."""
    if end.length_mm < THT_MIN_LEAD_MM:
        return (f"the leads found stick out {end.length_mm:.2f} mm, less than a through-hole lead needs to pass a board "
                f"({THT_MIN_LEAD_MM} mm): an SMD part's contacts, or not the leads' end")
    up = -end.axis
    far = float((points @ up).max())
    for d in candidate_axes(normals):
        if abs(d @ up) > np.sin(np.radians(10.0)):
            continue
        pads = lead_end(points, d)
        if (pads is not None and pads.length_mm <= PAD_MAX_MM
                and np.median(far - pads.sections_mm @ up) <= PAD_LAYER_MM):
            return (f"the {end.lead_count} leads found ({end.length_mm:.1f} mm long) stand on {pads.lead_count} flat "
                    f"contacts that stick out {pads.length_mm:.1f} mm sideways at the part's far side: an SMD part's "
                    "mating posts and pads")
    return ""


def _best_end(points: np.ndarray, normals: np.ndarray) -> LeadEnd | None:
    """The lead end of the part (see the module docstring, 2-4), or None: each candidate's axis refined
    to its leads' sides (ends whose sides do not decide their axis come last), then the most leads, then
    the shortest."""
    ends = []
    for d in candidate_axes(normals):
        end = lead_end(points, d)
        if end is None:
            continue
        axis = refined_axis(points, normals, end)
        if axis is not None and axis @ end.axis > np.cos(np.radians(0.05)):
            refined = end  # the candidate was the leads' axis already (as CAD draws them): no second look
        else:
            refined = lead_end(points, axis) if axis is not None else None
        if refined is not None:
            end = refined
        if all(end.axis @ e.axis < np.cos(np.radians(3.0)) for _, e in ends):
            ends.append((refined is None, end))
    if not ends:
        return None
    ends = [e for unrefined, e in ends if not unrefined] or [e for _, e in ends]
    most = max(e.lead_count for e in ends)
    return min((e for e in ends if e.lead_count >= 0.8 * most), key=lambda e: e.length_mm)


def units_from_geometry(part) -> str | None:
    """'mm', 'in' or 'm': the first unit (mm first) in which ``part`` (coordinates as read, any placement)
    has the size of a through-hole part and leads as wide as real ones (``LEAD_WIDTHS_MM``); None where no
    unit does (the geometry cannot tell)."""
    from setup_tools.cad.loading import UNITS_MM

    for name in ("mm", "in", "m"):
        scaled = replace(part, vertices_mm=part.vertices_mm * UNITS_MM[name])
        extent = float(np.max(np.ptp(scaled.vertices_mm, axis=0)))
        if not PART_EXTENT_MM[0] <= extent <= PART_EXTENT_MM[1]:
            continue
        points, normals = surface_points(scaled)
        end = _best_end(points, normals)
        if end is not None and LEAD_WIDTHS_MM[0] <= float(np.median(end.widths_mm)) <= LEAD_WIDTHS_MM[1]:
            return name
    return None


def candidate_axes(normals: np.ndarray) -> list[np.ndarray]:
    """Unit directions, both signs, where a CAD part's leads may point (see the module docstring)."""
    a1 = _mode(normals, normals[:400])
    seeds = normals[:400] - np.outer(normals[:400] @ a1, a1)
    seeds = seeds[np.linalg.norm(seeds, axis=1) > 0.5]
    a2 = _mode(normals, seeds / np.linalg.norm(seeds, axis=1, keepdims=True)) if len(seeds) else _perpendicular(a1)
    a2 = a2 - (a2 @ a1) * a1
    a2 /= np.linalg.norm(a2)
    tensor = np.linalg.eigh(normals.T @ normals)[1].T
    out = []
    for d in [a1, a2, np.cross(a1, a2), *tensor]:
        if all(abs(d @ o) < np.cos(np.radians(3.0)) for o in out):
            out.append(d)
    return [s * d for d in out for s in (1.0, -1.0)]


def lead_end(points: np.ndarray, axis: np.ndarray) -> LeadEnd | None:
    """The leads at the far end of ``points`` along ``axis`` (object frame, unit), or None where that end
    shows no narrow cross-sections for ``MIN_LEAD_MM`` before a wider one (or none at all)."""
    from scipy.sparse.csgraph import connected_components

    up = -axis
    h = points @ up
    low = float(h.min())
    e1 = _perpendicular(up)
    basis = np.stack([e1, np.cross(up, e1)]).T
    tip = h < low + MIN_LEAD_MM
    if not _sections(points[tip] @ basis, h[tip] - low)[1].all():  # a wide section at the very end: no leads
        return None
    near = h < low + SCAN_MM
    h = h[near]
    uv = points[near] @ basis
    slab = np.floor((h - low) / SLAB_MM).astype(np.int64)
    cluster, narrow = _sections(uv, h - low)
    count = len(narrow)
    cluster_slab = np.zeros(count, dtype=np.int64)
    cluster_slab[cluster] = slab
    wide = np.flatnonzero(~narrow)
    if not len(wide):
        return None
    body_slab = int(cluster_slab[wide].min())
    if body_slab * SLAB_MM < MIN_LEAD_MM:
        return None
    in_body = np.isin(cluster, wide[cluster_slab[wide] == body_slab])
    seating = float(h[in_body].min())
    lead = cluster_slab[cluster] < body_slab
    sizes = np.bincount(cluster[lead], minlength=count)
    centres = np.zeros((count, 3))
    np.add.at(centres, cluster[lead], np.column_stack([uv[lead], h[lead]]))
    kept = np.flatnonzero(sizes >= 3)
    if not len(kept):
        return None
    sections = (centres[kept] / sizes[kept, None]) @ np.stack([e1, np.cross(up, e1), up])
    centres = centres[kept, :2] / sizes[kept, None]
    # one position per lead: the cross-section centres of all slabs joined where closer than the finest pitch,
    # seen in two slabs at least (a fragment of a sparse cross-section is no lead)
    joined = connected_components(near_pairs(centres, JOIN_MM), directed=False)[1]
    slabs_seen = [len(np.unique(cluster_slab[kept[joined == j]])) for j in range(joined.max() + 1)]
    groups = [j for j, seen in enumerate(slabs_seen) if seen >= 2]
    if not groups:
        return None
    positions = np.array([centres[joined == j].mean(axis=0) for j in groups])
    widths = np.array([_width(uv[np.isin(cluster, kept[joined == j])] - p) for j, p in zip(groups, positions)])
    return LeadEnd(axis, seating, seating - low, positions, widths, sections)


def _sections(uv: np.ndarray, height: np.ndarray):
    """(cluster (N,) int64, narrow (C,) bool): the points of each ``SLAB_MM`` slab closer than ``GAP_MM``
    joined into cross-sections, and whether each fits in a lead's square."""
    from scipy.sparse.csgraph import connected_components

    slab = np.floor(height / SLAB_MM)
    cluster = connected_components(near_pairs(np.column_stack([uv, slab * 10.0 * SCAN_MM]), GAP_MM),
                                   directed=False)[1]
    count = int(cluster.max()) + 1 if len(cluster) else 0
    return cluster, fits_square(uv, cluster, count, SECTION_MAX_MM)


def refined_axis(points: np.ndarray, normals: np.ndarray, end: LeadEnd) -> np.ndarray | None:
    """The lead axis from the leads' side faces: the direction square to their normals (their normal
    tensor's null direction), within 20 deg of ``end.axis``; None where the sides do not decide it."""
    up = -end.axis
    h = points @ up
    side = (h < end.seating_mm - 0.2 * end.length_mm) & (np.abs(normals @ up) < 0.5)
    if np.count_nonzero(side) < 30:
        return None
    values, vectors = np.linalg.eigh(normals[side].T @ normals[side])
    d = vectors[:, 0]
    if values[0] > 0.1 * values[1] or abs(d @ end.axis) < np.cos(np.radians(20.0)):
        return None
    return d if d @ end.axis > 0 else -d


def near_pairs(xy: np.ndarray, radius: float):
    """The (N, N) sparse adjacency of the points ``xy`` closer than ``radius``: what ``connected_components`` joins."""
    from scipy.sparse import coo_matrix
    from scipy.spatial import cKDTree

    pairs = cKDTree(xy).query_pairs(radius, output_type="ndarray")
    return coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(xy),) * 2)


def _width(uv: np.ndarray) -> float:
    """The narrowest extent of ``uv`` (centred points) over 90 directions."""
    angles = np.radians(np.arange(0.0, 180.0, 2.0))
    proj = uv @ np.stack([np.cos(angles), np.sin(angles)])
    return float((np.percentile(proj, 98, axis=0) - np.percentile(proj, 2, axis=0)).min())


def _mode(normals: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The unit direction (sign-free) the most normals lie within ``_MODE_DEG`` of, among ``seeds``,
    refined as the main axis of those normals."""
    near = np.abs(seeds[:100] @ normals[:5000].T) > np.cos(np.radians(_MODE_DEG))
    best = seeds[int(near.sum(axis=1).argmax())]
    group = normals[np.abs(normals @ best) > np.cos(np.radians(_MODE_DEG))]
    d = np.linalg.eigh(group.T @ group)[1][:, -1]
    return d if d @ best > 0 else -d


def _across(normals: np.ndarray, up: np.ndarray) -> np.ndarray:
    """A unit direction square to ``up``: the main normal direction across it (the frame's x)."""
    flat = normals - np.outer(normals @ up, up)
    keep = np.linalg.norm(flat, axis=1) > 0.7
    if np.count_nonzero(keep) < 10:
        return _perpendicular(up)
    flat = flat[keep] / np.linalg.norm(flat[keep], axis=1, keepdims=True)
    d = _mode(flat, flat[:400])
    d = d - (d @ up) * up
    return d / np.linalg.norm(d)


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """A unit vector square to ``v`` (fixed choice)."""
    e = np.cross(v, [1.0, 0.0, 0.0] if abs(v[0]) < 0.9 else [0.0, 1.0, 0.0])
    return e / np.linalg.norm(e)
