"""CAD mesh -> pin instances: sample, run the network, vote onto a refined surface, one region per lead.

``segment_part(part)`` is the whole path the set-up uses:

1. ``points`` points per cloud (the count the net was trained with: denser
   clouds are outside what it has seen), area-weighted with face normals;
   ``runs`` clouds (fresh samples, each turned about z by another angle:
   test-time augmentation), by default one per ``MM2_PER_RUN`` of surface,
   4..12, so that large parts get as many points per pin as small ones;
2. pin probability per point from the ONNX net (``infer``);
3. voting on a surface fine enough to carry the border, whatever the
   exporter's triangles: each point votes the mean probability of its
   ``vote_k`` (15) nearest points; a face whose corners, edge midpoints and
   centre do not all vote alike is cut in two across its longest edge until no
   edge exceeds ``refine_mm`` (0.3 mm), a face voting pin all over until
   ``lead_face_mm`` (0.6 mm, for step 4); then each face takes the vote at its
   centre (a big body-bottom triangle touching a lead, or drawn from lead hole
   to lead hole, is cut down and only its pieces on the lead are pin);
4. the pin faces cut into one region per lead by cross-sections along z
   (``leads``): a pin-labelled body bottom or shell ends the leads below it
   and joins none of them; a region with fewer than ``min_points`` pin points
   on it, less than ``min_area_mm2``, shorter than ``min_length_mm`` (1 mm:
   fragments at a body's underside; THT leads stick out further), or not
   reaching below the board plane (z = 0: above the seating plane) goes back
   to the body;
5. per instance: axis and width fitted to the lead's own side faces
   (``pin_geometry``), base/tip at the ends, oriented away from the body; like
   leads (widths within 0.05 mm) take one width; a pin no lead of the geometry
   runs along is a problem (``Segmentation.refusal``); pins numbered by base
   position in the file's frame (x, then y);
6. with a grasp, only pins whose axis lies within ``max_angle_deg`` of the
   insertion direction (the grasp's -y, in the object frame) stay pins;
7. warnings where the pins look wrong (``checks``: off the pitch, unlike the
   others, wider than the pitch), for a person to check the views.

Input: object frame, mm, any placement: the steps above run in the part's
canonical frame (``part_frame``: leads along -z, seating plane z = 0, the frame
the net was trained in) and the labelled mesh and pins are moved back.

An SMD part whose posts or pads look like a lead end
(``part_frame.not_through_hole``) gets no pins and a one-line refusal
(``Segmentation.refusal``).  Where no end of the geometry shows a lead, the
network runs in the file's own frame and its pins are kept where they stick out
below the body as through-hole leads do: right for a part in KiCad's frame whose
leads the cross-sections miss (a few KiCad radial parts); an SMD part turned out
of that frame (an SMD DIP socket: some contacts taken for pins) gets none and the
refusal that says what to give.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from service.core.errors import UserError
from service.core.transforms import apply
from setup_tools.cad.mesh import BODY, METAL, PLASTIC, PartMesh, Pin
from setup_tools.segmentation import DEFAULT_MODEL
from setup_tools.segmentation.checks import pin_warnings
from setup_tools.segmentation.infer import load_net
from setup_tools.segmentation.leads import split_leads
from setup_tools.segmentation.part_frame import HINT, JOIN_MM, PART_EXTENT_MM, SLAB_MM, THT_MIN_LEAD_MM, near_pairs, part_frame
from setup_tools.segmentation.sampling import sample_surface

log = logging.getLogger(__name__)

MM2_PER_RUN = 400.0
# The cut faces of ``_vote`` at most (~0.3 GB): a bound on time and memory, a refusal beyond.
MAX_VOTE_FACES = 3_000_000
# The board plane of the network's frame: a region that does not reach below it is no lead (a mating post, a shell).
BOARD_Z_MM = 0.0


@dataclass(frozen=True)
class Segmentation:
    """What ``segment_part`` found.

    part : the labelled mesh (possibly with split faces): face_labels BODY / pin k, pins, METAL on pins
    source_face : (F,) int64 index of the input face each face of ``part`` is (a piece of)
    points_mm, probability : (N, 3) the sampled points (all runs) and their pin probability
    dropped_pins : pins found but not pointing along the grasp's insertion direction
    seconds : wall time of sampling + network + voting + instances (the ONNX session, opened once per
        process and model file, not included)
    """

    part: PartMesh
    source_face: np.ndarray
    points_mm: np.ndarray
    probability: np.ndarray
    dropped_pins: tuple = ()
    warnings: tuple = ()
    seconds: float = 0.0
    model: str = ""
    net_T_obj: np.ndarray | None = None  # 4x4: the canonical frame it was segmented in (``part_frame``)
    problems: tuple = ()  # pins that cannot be leads (also in ``warnings``): a build refuses them
    not_through_hole: str = ""  # why the part has no through-hole leads (also in ``warnings``): no pins

    def refusal(self) -> str | None:
        """One line for a build to refuse these pins with, or None: the segmentation is wrong, not the pose,
        or the part has no through-hole leads to inspect."""
        if self.not_through_hole:
            return self.not_through_hole
        if not self.problems:
            return None
        return (f"{self.problems[0]}{f' (and {len(self.problems) - 1} more)' if len(self.problems) > 1 else ''}: "
                f"the pin segmentation is wrong here; check its views (pinspect-setup segment) and give the pins by "
                f"hand (--pins)")

    @property
    def pins(self) -> tuple:
        return self.part.pins

    def point_labels(self, points_mm: np.ndarray, face_index: np.ndarray) -> np.ndarray:
        """(N,) int32 label (BODY / pin k) at points on the input mesh, given the input face of each.

        A point takes the label of the nearest face centre among the pieces of its own input face.
        """
        from scipy.spatial import cKDTree

        f = self.part.faces
        centres = self.part.vertices_mm[f].mean(axis=1)
        # a fourth coordinate far apart per input face keeps every query inside its own face's pieces
        gap = 1e3 * (1.0 + np.abs(centres).max())
        tree = cKDTree(np.column_stack([centres, self.source_face * gap]))
        _, nearest = tree.query(np.column_stack([points_mm, np.asarray(face_index) * gap]))
        return self.part.face_labels[nearest]

    def to_dict(self) -> dict:
        rows = []
        for pin in self.pins:
            rows.append({
                "id": int(pin.index),
                "faces": int(np.count_nonzero(self.part.face_labels == pin.index)),
                "base_mm": [round(float(x), 4) for x in pin.base_mm],
                "tip_mm": [round(float(x), 4) for x in pin.tip_mm],
                "axis": [round(float(x), 5) for x in pin.axis],
                "length_mm": round(pin.length_mm, 4),
                "diameter_mm": round(float(pin.diameter_mm), 4),
            })
        frame = {} if self.net_T_obj is None else {
            "insertion_axis": [round(float(x), 5) + 0.0 for x in -self.net_T_obj[2, :3]],  # (+ 0.0: no -0.0)
            "seating_mm": round(float(-self.net_T_obj[2, 3]), 4)}  # along -axis, the file's frame
        return {"part": self.part.name, "pin_count": len(self.pins), "pins": rows, **frame,
                "dropped_pins": len(self.dropped_pins), "warnings": list(self.warnings),
                "seconds": round(self.seconds, 3), "model": self.model}


def segment_part(
    part: PartMesh,
    *,
    model: str | Path = DEFAULT_MODEL,
    insertion_direction: np.ndarray | None = None,
    insertion_axis: np.ndarray | None = None,
    seating_mm: float | None = None,
    points: int | None = None,
    runs: int | None = None,
    vote_k: int = 15,
    refine_mm: float = 0.3,
    lead_face_mm: float = 0.6,
    min_points: int = 5,
    min_area_mm2: float = 0.05,
    min_length_mm: float = 1.0,
    max_angle_deg: float = 45.0,
    seed: int = 0,
) -> Segmentation:
    """Pin instances of ``part`` (object frame, mm, any placement); see the module docstring.

    The mesh is moved into its canonical frame (``part_frame``: leads along -z, seating plane z = 0, the
    network's frame), segmented there, and the result moved back.  ``insertion_axis`` / ``seating_mm``: the
    leads' direction and the seating plane's height along -axis (object frame), given where the geometry
    cannot decide.  ``insertion_direction``: (3,) object-frame direction the pins must point along (from a
    grasp: :func:`grasp_insertion_direction`), or None to keep every pin.  ``points``: per cloud (default: the
    count the net was trained with); ``runs``: clouds (default: by surface area, see above).  UserError for
    a mesh whose size is not a THT part's in mm, one with no area, or one without a frame to find.
    """
    extent = float(np.max(part.bounds_mm()[1] - part.bounds_mm()[0]))
    if not PART_EXTENT_MM[0] <= extent <= PART_EXTENT_MM[1]:  # (larger: _vote's cuts would take minutes and GB)
        raise UserError(
            f"{part.name}: the part is {extent:.4g} mm across, not the size of a through-hole part - it looks like "
            "it is in metres or inches, not mm; load it with its units (--units m or --units in)"
        )
    if (runs is not None and runs < 1) or (points is not None and points < vote_k):
        raise UserError(f"{part.name}: runs must be >= 1 and points >= {vote_k}, got runs={runs}, points={points}")
    net = load_net(str(model))  # opened once per process (~0.3 s), not counted in ``seconds``
    started = time.perf_counter()
    frame = part_frame(part, insertion_axis=insertion_axis, seating_mm=seating_mm)  # (identity where no leads)
    if frame.not_through_hole:  # an SMD part: nothing for the network to find
        return _not_through_hole(part, f"{frame.not_through_hole}; pinspect inspects through-hole leads only (if the "
                                 "part has some, give their direction, --insertion-axis, or the pins by hand, --pins)",
                                 frame, started, model)
    obj_T_net = np.linalg.inv(frame.net_T_obj)
    moved = part.transformed(frame.net_T_obj)
    count = points or net.points
    if runs is None:
        tri = moved.vertices_mm[moved.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        runs = int(np.clip(np.ceil(area / MM2_PER_RUN), 4, 12))
    rng = np.random.default_rng(seed)
    try:
        clouds = [sample_surface(moved.vertices_mm, moved.faces, count, rng=rng) for _ in range(runs)]
    except ValueError:
        raise UserError(f"{part.name}: the mesh has no surface area to segment") from None
    probs = []
    for i, (pts, nrm, _) in enumerate(clouds):
        probs.append(net.pin_probability(pts, nrm, turns_rad=(2 * np.pi * i / runs,)))
    points_mm = np.concatenate([c[0] for c in clouds])
    probability = np.concatenate(probs)

    vertices, faces, source_face, face_pin = _vote(moved, points_mm, probability, vote_k=vote_k, refine_mm=refine_mm,
                                                   lead_face_mm=lead_face_mm)
    labels, pins = _instances(vertices, faces, face_pin, points_mm, probability,
                              min_points=min_points, min_area_mm2=min_area_mm2, min_length_mm=min_length_mm)
    dropped = ()
    if insertion_direction is not None and pins:
        d = frame.net_T_obj[:3, :3] @ np.asarray(insertion_direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        along = [p.axis @ d >= np.cos(np.radians(max_angle_deg)) for p in pins]
        keep = [p for p, ok in zip(pins, along) if ok]
        dropped = tuple(p for p, ok in zip(pins, along) if not ok)
        labels, pins = _renumber(labels, keep)
    unframed = 0
    if frame.source == "file" and pins and not _below_the_body(vertices, faces, labels, pins):
        unframed = len(pins)
        labels, pins = _renumber(labels, [])
    pins = _equal_widths(pins)
    sections = None if frame.leads is None else apply(frame.net_T_obj, frame.leads.sections_mm)
    problems = [] if sections is None else _phantoms(part.name, pins, sections) + _missed(part.name, pins, sections,
                                                                                          frame.net_T_obj)
    warnings = pin_warnings(part.name, pins) + problems
    if not pins:
        message = f"{part.name}: no pins found" + (
            f" ({len(dropped)} found but none along the insertion direction)" if dropped else "")
        if frame.source == "file":
            found = (f" (the {unframed} the network found there do not stick out {THT_MIN_LEAD_MM} mm below the body: "
                     "not leads)") if unframed else ""
            message += (f"; the geometry shows no leads, so the file's own frame was used (leads along -z){found}: "
                        f"{HINT}")
            problems.append(message)
        warnings.append(message)
    for message in warnings:
        log.warning("%s", message)
    labelled = PartMesh(
        name=part.name, vertices_mm=vertices, faces=faces, face_labels=labels,
        face_materials=np.where(labels > BODY, METAL, PLASTIC), pins=pins,
    ).transformed(obj_T_net)
    labels, pins = _renumber(labelled.face_labels, sorted(
        labelled.pins, key=lambda p: (round(p.base_mm[0], 2), round(p.base_mm[1], 2))))  # numbered in the file's frame
    labelled = replace(labelled, face_labels=labels, pins=pins)
    dropped = tuple(replace(p, base_mm=apply(obj_T_net, p.base_mm[None])[0], tip_mm=apply(obj_T_net, p.tip_mm[None])[0])
                    for p in dropped)
    return Segmentation(labelled, source_face, apply(obj_T_net, points_mm), probability, dropped, tuple(warnings),
                        time.perf_counter() - started, str(model), frame.net_T_obj, tuple(problems))


def _not_through_hole(part: PartMesh, reason: str, frame, started: float, model) -> Segmentation:
    """No pins, and the one line a build refuses ``part`` with: it has no through-hole leads (``reason``)."""
    message = f"{part.name}: no through-hole leads - {reason}"
    log.warning("%s", message)
    n = len(part.faces)
    body = replace(part, face_labels=np.full(n, BODY, dtype=np.int32), face_materials=np.full(n, PLASTIC), pins=())
    return Segmentation(body, np.arange(n), np.zeros((0, 3)), np.zeros(0), warnings=(message,),
                        seconds=time.perf_counter() - started, model=str(model), net_T_obj=frame.net_T_obj,
                        not_through_hole=message)


def grasp_insertion_direction(g_T_obj: np.ndarray) -> np.ndarray:
    """(3,) the grasp's insertion direction (g's -y: pins point away from the palm) in the object frame."""
    return -np.asarray(g_T_obj, dtype=np.float64)[1, :3]


def _vote(part: PartMesh, points_mm, probability, *, vote_k: int, refine_mm: float, lead_face_mm: float,
          rounds: int = 40):
    """(vertices, faces, source face (F,), face is pin (F,) bool): faces cut in two across their longest
    edge while they are too long for the pin/body border they hold, then every face voted at its centre.

    A face whose corners, edge midpoints and centre do not all vote alike holds the border: it is cut until
    no edge exceeds ``refine_mm``, so the border runs through small faces only, wherever the exporter put its
    triangle edges - a big body triangle that merely touches a lead (a vendor's body bottom, drawn from lead
    hole to lead hole, every corner on a lead) is cut down to pieces the size of the border, and only the
    pieces on the lead take its label.  A face voting pin all over is cut down to ``lead_face_mm``, small
    enough for the lead cross-sections (``leads``).  Longest-edge cuts keep a long thin lead face from
    turning into thousands of slivers.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(points_mm)
    # each point's vote: the mean probability of its vote_k nearest points; a location takes the vote of its
    # nearest point (one neighbour per query instead of vote_k: the cuts ask for many locations)
    _, idx = tree.query(points_mm, k=min(vote_k, len(points_mm)))
    point_vote = probability[idx.reshape(len(points_mm), -1)].mean(axis=1) > 0.5

    def pin_vote(p):
        return point_vote[tree.query(p)[1]]

    vertices, faces = part.vertices_mm, part.faces
    source = np.arange(len(faces))
    vertex_pin = pin_vote(vertices)
    longest = _longest_edge(vertices, faces)[1]
    unsettled = np.flatnonzero(longest > refine_mm)
    for _ in range(rounds):
        if not len(unsettled):
            break
        f = faces[unsettled]
        corner = vertex_pin[f]
        tri = vertices[f]
        probes = np.concatenate([(tri + np.roll(tri, -1, axis=1)) / 2, tri.mean(axis=1, keepdims=True)], axis=1)
        votes = np.concatenate([corner, pin_vote(probes.reshape(-1, 3)).reshape(len(f), 4)], axis=1)
        mixed = votes.any(axis=1) & ~votes.all(axis=1)
        cut = unsettled[mixed | (votes.all(axis=1) & (longest[unsettled] > lead_face_mm))]
        if not len(cut):
            break
        if len(faces) + len(cut) > MAX_VOTE_FACES:
            raise UserError(f"{part.name}: the pin/body border would need more than {MAX_VOTE_FACES:,} faces - a mesh "
                            "this size is not one through-hole part in mm (check --units), or give the pins by hand "
                            "(--pins)")
        keep = len(faces) - len(cut)
        vertices, faces = _bisect(vertices, faces, cut)
        vertex_pin = np.concatenate([vertex_pin, pin_vote(vertices[len(vertex_pin):])])
        source = np.concatenate([np.delete(source, cut), np.tile(source[cut], 2)])
        longest = np.concatenate([np.delete(longest, cut), _longest_edge(vertices, faces[keep:])[1]])
        unsettled = keep + np.flatnonzero(longest[keep:] > refine_mm)
    return vertices, faces, source, pin_vote(vertices[faces].mean(axis=1))


def _longest_edge(vertices: np.ndarray, faces: np.ndarray):
    """((F,) index i of each face's longest edge, from corner i to corner i + 1; (F,) its length)."""
    tri = vertices[faces]
    length = np.linalg.norm(np.roll(tri, -1, axis=1) - tri, axis=2)
    i = length.argmax(axis=1)
    return i, length[np.arange(len(faces)), i]


def _bisect(vertices: np.ndarray, faces: np.ndarray, cut: np.ndarray):
    """The faces ``cut`` (indices) each cut in two at the midpoint of their longest edge (the winding kept;
    new vertices appended; the two halves appended after the uncut faces, first halves first)."""
    f = faces[cut]
    i, _ = _longest_edge(vertices, f)
    rows = np.arange(len(f))
    a, b, c = f[rows, i], f[rows, (i + 1) % 3], f[rows, (i + 2) % 3]
    m = len(vertices) + rows
    halves = np.concatenate([np.stack([a, m, c], axis=1), np.stack([m, b, c], axis=1)])
    return np.concatenate([vertices, (vertices[a] + vertices[b]) / 2]), np.concatenate([np.delete(faces, cut, axis=0), halves])


def _instances(vertices, faces, face_pin, points_mm, probability, *, min_points: int, min_area_mm2: float,
               min_length_mm: float):
    """(face_labels (F,) int32, pins): the pin faces cut into one region per lead (``leads.split_leads``),
    regions not shaped like a lead back to the body."""
    from scipy.spatial import cKDTree

    labels = np.zeros(len(faces), dtype=np.int32)
    sel = np.flatnonzero(face_pin)
    if not len(sel):
        return labels, ()
    lead = split_leads(vertices, faces[sel])
    tri = vertices[faces[sel]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    count = int(lead.max()) + 1
    lead_area = np.bincount(lead, weights=area, minlength=count)
    # pin points supporting each lead: nearest pin face of every point predicted pin
    pin_points = points_mm[probability > 0.5]
    support = np.zeros(count)
    if len(pin_points):
        _, nearest = cKDTree(tri.mean(axis=1)).query(pin_points)
        support = np.bincount(lead[nearest], minlength=count)
    body = faces[~face_pin]
    body_centre = vertices[_used(len(vertices), body)].mean(axis=0) if len(body) else vertices.mean(axis=0)
    pins = []
    ok = (support >= min_points) & (lead_area >= min_area_mm2)
    ok[0] = False  # faces in no lead
    for c in np.flatnonzero(ok):
        mine = lead == c
        geometry = pin_geometry(tri[mine], area[mine], body_centre)
        through_board = tri[mine][:, :, 2].min() < BOARD_Z_MM  # a THT lead goes through the board
        if through_board and np.linalg.norm(geometry[1] - geometry[0]) >= min_length_mm:
            pins.append((sel[mine], geometry))
    out = []
    for k, (face_idx, (base, tip, diameter)) in enumerate(pins, start=1):
        labels[face_idx] = k
        out.append(Pin(k, base, tip, diameter))
    return labels, tuple(out)


def _used(count: int, faces: np.ndarray) -> np.ndarray:
    """(count,) bool: the vertices ``faces`` use (a mask: no sort, unlike np.unique)."""
    mask = np.zeros(count, dtype=bool)
    mask[faces.reshape(-1)] = True
    return mask


# The last refinement of a lead's axis takes only faces within ~3 deg of square to it: its true sides, not
# a tip's taper or a chamfer (a Phoenix MSTB lead's one-sided taper tilted its fitted axis 1-2.8 deg).
SIDE_SQUARE = 0.05


def pin_geometry(tri: np.ndarray, area: np.ndarray, body_centre: np.ndarray):
    """(base, tip, width) of one pin's triangles (M, 3, 3), fitted to its own side faces.

    Axis: the direction square to the side faces' normals (a prism's or a cylinder's sides; their normal
    tensor's null direction), found from the PCA axis and refined twice, then once more on the faces within
    ``SIDE_SQUARE`` of square to it; the chamfer, the tip face and any body face take no part. Width: across the
    pair of opposite sides closest together, each side's offset the area-weighted median of its faces' distances
    from the axis along their own normals (a square lead's side, a round lead's diameter less the facets' sag).
    Base and tip: the corners' extent along the axis through the sides' centroid, the base the end nearer
    ``body_centre``.
    """
    centres = tri.mean(axis=1)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = cross / np.maximum(np.linalg.norm(cross, axis=1), 1e-30)[:, None]
    w = area / area.sum()
    centroid = w @ centres
    cov = (centres - centroid).T @ ((centres - centroid) * w[:, None])
    axis = np.linalg.eigh(cov)[1][:, -1]
    side = np.ones(len(tri), dtype=bool)
    for limit in (0.3, 0.3, SIDE_SQUARE):
        sides = np.abs(normals @ axis) < limit
        if area[sides].sum() < (0.5 if limit > SIDE_SQUARE else 0.25) * area.sum():
            break
        side = sides
        values, vectors = np.linalg.eigh((normals[side] * area[side, None]).T @ normals[side])
        if values[0] > 0.1 * values[1]:
            break
        axis = vectors[:, 0] if vectors[:, 0] @ axis > 0 else -vectors[:, 0]
    if area[side].sum() > 0.25 * area.sum():
        centroid = (area[side] / area[side].sum()) @ centres[side]
    corners = tri.reshape(-1, 3)
    t = (corners - centroid) @ axis
    base_end, tip_end = centroid + t.min() * axis, centroid + t.max() * axis
    if np.linalg.norm(base_end - body_centre) > np.linalg.norm(tip_end - body_centre):
        base_end, tip_end = tip_end, base_end
    return base_end, tip_end, _side_width(centres[side] - centroid, normals[side], area[side], axis, corners - centroid)


def _side_width(offsets: np.ndarray, normals: np.ndarray, area: np.ndarray, axis: np.ndarray,
                corners: np.ndarray) -> float:
    """The width across the closest pair of opposite side faces (see :func:`pin_geometry`); the smallest
    caliper width of the corners where no pair of opposite sides is found (a pair whose sides lie on the
    wrong side of the axis, a jogged lead fitted with a slanted one, measured -0.72 mm)."""
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    distance = np.einsum("ij,ij->i", offsets, normals)
    angles = np.radians(np.arange(0.0, 180.0, 3.0))
    u = np.outer(np.cos(angles), e1) + np.outer(np.sin(angles), e2)  # (A, 3)
    facing = normals @ u.T  # (S, A)
    best = np.inf
    least = 0.05 * area.sum()
    for k in range(len(angles)):
        plus, minus = facing[:, k] > np.cos(np.radians(25.0)), facing[:, k] < -np.cos(np.radians(25.0))
        if plus.any() and minus.any() and area[plus].sum() >= least and area[minus].sum() >= least:
            width = _weighted_median(distance[plus], area[plus]) + _weighted_median(distance[minus], area[minus])
            if width > 0:  # sides on the wrong side of the axis (a jogged lead's bend) are no pair
                best = min(best, width)
    if np.isfinite(best):
        return float(best)
    uv = np.stack([corners @ e1, corners @ e2], axis=1)
    proj = uv @ np.stack([np.cos(angles), np.sin(angles)])
    return float((proj.max(axis=0) - proj.min(axis=0)).min())


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def _equal_widths(pins: tuple, *, tol_mm: float = 0.05) -> tuple:
    """``pins`` with the widths of like leads (widths within ``tol_mm`` of their neighbours in size) set to
    their median: one lead shape, one width (it sets the allowed deviation)."""
    if len(pins) < 2:
        return pins
    widths = np.array([p.diameter_mm for p in pins])
    order = np.argsort(widths)
    group = np.cumsum(np.r_[0, np.diff(widths[order]) > tol_mm])
    out = widths.copy()
    for g in np.unique(group):
        out[order[group == g]] = np.median(widths[order[group == g]])
    return tuple(replace(p, diameter_mm=float(w)) for p, w in zip(pins, out))


def _phantoms(name: str, pins: tuple, sections_mm: np.ndarray) -> list[str]:
    """One line per pin no lead of the geometry runs along (network frame): no narrow cross-section of the
    part's lead end (``part_frame``) lies within a lead's width of its axis below the seating plane."""
    out = []
    for pin in pins:
        rel = sections_mm - pin.base_mm
        along = np.clip(rel @ pin.axis, 0.0, pin.length_mm)
        gap = np.linalg.norm(rel - along[:, None] * pin.axis, axis=1)
        if not np.any(gap < max(0.5, pin.diameter_mm)):
            out.append(f"{name}: pin {pin.index} at {np.round(pin.tip_mm, 2).tolist()} mm is no lead of the geometry "
                       "(nothing narrow stands out of the body there)")
    return out


def _missed(name: str, pins: tuple, sections_mm: np.ndarray, net_T_obj: np.ndarray) -> list[str]:
    """One line per lead of the geometry no pin runs along (network frame): narrow cross-sections of the
    part's lead end joined closer than the finest pitch, none within a lead's width of a pin's axis, that
    reach the pins' tips over half their length (a vendor 2x31 socket's lead the network left out: 61 pins, that lead never inspected)."""
    from scipy.sparse.csgraph import connected_components

    free = np.ones(len(sections_mm), dtype=bool)
    for pin in pins:
        rel = sections_mm - pin.base_mm
        along = np.clip(rel @ pin.axis, 0.0, pin.length_mm)
        free &= np.linalg.norm(rel - along[:, None] * pin.axis, axis=1) >= max(0.5, pin.diameter_mm)
    loose = sections_mm[free]
    if len(loose) < 2:
        return []
    group = connected_components(near_pairs(loose[:, :2], JOIN_MM), directed=False)[1]
    tips = np.median([p.tip_mm[2] for p in pins]) if pins else -np.inf
    length = np.median([p.length_mm for p in pins]) if pins else 0.0
    out = []
    for g in np.unique(group):
        members = loose[group == g]
        # a lead like the others: down to their tips, over half their length (not a jog's, a post's or a
        # tab's stub under the body)
        if members[:, 2].min() <= tips + SLAB_MM and np.ptp(members[:, 2]) >= 0.5 * length - SLAB_MM:
            end = apply(np.linalg.inv(net_T_obj), members[np.argmin(members[:, 2])][None])[0]
            out.append(f"{name}: a lead ending near {np.round(end, 2).tolist()} mm (the file's frame) that no pin "
                       "found runs along")
    return out


def _below_the_body(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, pins) -> bool:
    """Whether every pin's tip sticks out ``THT_MIN_LEAD_MM`` below the body's lowest point (network frame,
    leads along -z): what through-hole leads do in a file drawn in KiCad's frame; pins found in a file
    placed otherwise (an SMD socket turned out of that frame) sit among the body's faces."""
    body = vertices[faces[labels == BODY]].reshape(-1, 3)
    return not len(body) or all(p.tip_mm[2] <= body[:, 2].min() - THT_MIN_LEAD_MM for p in pins)


def _renumber(labels: np.ndarray, keep: list):
    """Labels and pins with only ``keep`` left, numbered 1..K in their order."""
    out = np.zeros_like(labels)
    pins = []
    for k, pin in enumerate(keep, start=1):
        out[labels == pin.index] = k
        pins.append(replace(pin, index=k))
    return out, tuple(pins)
