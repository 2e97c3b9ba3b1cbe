"""Shape templates for the constrained 3-DOF search: 3-D model edge points per angle and pyramid level.

For every template angle the part (without fingers) is rendered at the chosen
inspection pose; edge pixels are located to sub-pixel precision with the
device's own edge detector (``service.vision.edges``), lifted to 3-D with the rendered
depth (the surface on the near side of the edge), and stored in the object
frame with their edge tangent and polarity.  Pins take part in the coarse
searches only with their first ``pin_search_length_mm`` and in the refinement and
the score with their first ``pin_pose_length_mm`` (a bent pin must not pull the
pose; the device also drops a pin whose points disagree); fingers are not
rendered here: the device masks the projected finger region at run time, where
the true relative position of part and fingers is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.bundle.contract import COARSE_LEVEL, MAX_TEMPLATE_POINTS, SEARCH_LEVELS, SYMBOL_LIMITS, search_rows_arrays
from service.core import transforms as T
from service.vision.edges import edge_offsets, smoothed
from setup_tools.cad.mesh import PartMesh
from setup_tools.sim.render import Lighting, Renderer, RenderItem
from setup_tools.sim.sensor import FULL_SCALE_GREY

_CANNY = (20, 50)


@dataclass(frozen=True)
class TemplateSet:
    """Concatenated templates; template k owns rows ``offsets[k]:offsets[k+1]`` of the point arrays.

    points_obj : (N, 3) float32 mm, object frame
    far_points_obj : (N, 3) float32, for outline points on a face seen edge-on: the far edge (else NaN)
    flip_normals_obj : (N, 3) float32, that face's normal: facing the camera -> the far edge is the outline
    tangents_obj : (N, 3) float32 unit edge tangents, object frame; in the image the gradient
        (dark -> bright) is the projected tangent (t_u, t_v) turned to (t_v, -t_u), so the tangent
        also carries the edge polarity
    labels : (N,) int16, 0 body / k pin k
    refine : (N,) uint8, 1 for points the least-squares refinement and the score use
    search_rows : {(level, whole_pins): ((M,) int64 rows selected at a search level, thinned to its
        pixel spacing; (K + 1,) int64 per-template slices into them)}; ``whole_pins`` False: pins only
        near their base (the first search), True: whole pins (the second search, when the pin check
        doubts the first pose)
    """

    angles_deg: np.ndarray
    points_obj: np.ndarray
    far_points_obj: np.ndarray
    flip_normals_obj: np.ndarray
    tangents_obj: np.ndarray
    labels: np.ndarray
    refine: np.ndarray
    offsets: np.ndarray
    search_rows: dict

    def arrays(self) -> dict:
        out = {
            "tmpl_angles_deg": self.angles_deg,
            "tmpl_points_obj": self.points_obj,
            "tmpl_far_points_obj": self.far_points_obj,
            "tmpl_flip_normals_obj": self.flip_normals_obj,
            "tmpl_tangents_obj": self.tangents_obj,
            "tmpl_labels": self.labels,
            "tmpl_refine": self.refine,
            "tmpl_offsets": self.offsets,
        }
        for key, rows in self.search_rows.items():
            out.update(zip(search_rows_arrays(*key), rows))
        return out


def angle_step_deg(max_radius_px: float, *, level: int = COARSE_LEVEL) -> float:
    """Angle step at which no model point moves more than 1.5 px at the coarse level between templates
    (the 3x3 spread of the response maps covers the rest)."""
    return float(np.degrees(1.5 * 2**level / max(max_radius_px, 1.0)))


WELD_MM = 0.05  # over a vendor exporter's cracks (0.001-0.05 mm), far under the finest lead (0.4 mm)


def welded(vertices: np.ndarray, faces: np.ndarray, tol_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) with the vertices of open edges (an edge only one face uses: where an exporter meshed
    faces apart) closer than ``tol_mm`` joined at their mean; faces that lose a corner to the join are dropped.
    A closed surface is left exactly as it is: joining every close pair chained a finely tessellated dome's
    vertices into one and moved an LED's template points by up to 0.09 mm, and its commissioned camera turn
    by 2 deg."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    vertices, same = np.unique(vertices, axis=0, return_inverse=True)  # a triangle soup's copies of one corner
    faces = same.reshape(-1)[faces]
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, uses = np.unique(edges, axis=0, return_counts=True)
    open_vertices = np.unique(unique[uses == 1])
    n = len(vertices)
    pairs = open_vertices[cKDTree(vertices[open_vertices]).query_pairs(tol_mm, output_type="ndarray")]
    if not len(pairs):
        return vertices, faces
    count, label = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)),
                                        directed=False)
    joined = np.zeros((count, 3))
    np.add.at(joined, label, vertices)
    joined /= np.bincount(label, minlength=count)[:, None]
    f = label[faces]
    return joined, f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]


class MeshEdges:
    """The part's edges with both adjacent faces, for exact depths of image edges.

    A rendered edge pixel lies on the projection of a mesh silhouette edge (one
    adjacent face towards the camera, the other away) or a crease; the depth
    buffer next to a curved silhouette is up to ~1 mm nearer than the silhouette
    itself, which would bias every off-centre pose.
    """

    def __init__(self, part: PartMesh, *, crease_deg: float = 30.0):
        import trimesh

        # welded: creases become adjacencies, also where an exporter meshed each face on its own and the copies
        # of an edge's vertices lie apart (a vendor KK-254 mesh: 386 pieces, no edge left to sample)
        tm = trimesh.Trimesh(*welded(part.vertices_mm, part.faces, WELD_MM), process=True)
        self.vertices = np.asarray(tm.vertices, dtype=np.float64)
        self.faces = np.asarray(tm.faces)
        self.pairs = np.asarray(tm.face_adjacency)
        self.edges = np.asarray(tm.face_adjacency_edges)
        self.normals = np.asarray(tm.face_normals, dtype=np.float64)
        self.crease = np.asarray(tm.face_adjacency_angles) > np.radians(crease_deg)

    def samples(self, camera, cam_T_obj: np.ndarray, *, step_px: float = 0.25):
        """Points along silhouette and crease edges at ``cam_T_obj``: (uv (S, 2), camera-frame xyz
        (S, 3), silhouette (S,) bool, edge_on (S, 3): the camera-frame normal of an adjacent face seen
        edge-on (within 3 deg), else zeros)."""
        v = T.apply(cam_T_obj, self.vertices)
        centres = v[self.faces].mean(axis=1)
        n = T.rotate_vectors(cam_T_obj, self.normals)
        facing = np.einsum("ij,ij->i", n, -centres / np.linalg.norm(centres, axis=1, keepdims=True))
        front = facing > 0
        f0, f1 = front[self.pairs[:, 0]], front[self.pairs[:, 1]]
        pick = (f0 != f1) | (self.crease & (f0 | f1))
        silhouette = (f0 != f1)[pick]
        grazing = np.abs(facing) < np.sin(np.radians(3.0))
        p0, p1 = self.pairs[pick, 0], self.pairs[pick, 1]
        edge_on = np.where(grazing[p0][:, None], n[p0], np.where(grazing[p1][:, None], n[p1], 0.0))
        a, b = v[self.edges[pick, 0]], v[self.edges[pick, 1]]
        length_px = np.linalg.norm(camera.project(a) - camera.project(b), axis=1)
        count = np.maximum(2, np.ceil(length_px / step_px).astype(int) + 1)
        seg = np.repeat(np.arange(len(a)), count)
        frac = ((np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count)) / np.repeat(count - 1, count))[:, None]
        xyz = a[seg] * (1 - frac) + b[seg] * frac
        return camera.project(xyz), xyz, silhouette[seg], edge_on[seg]


_CROP_MARGIN_PX = 16  # beyond the rendered rectangle: wider than the smoothing, Canny and erosion kernels


def edge_points(result, camera, cam_T_obj: np.ndarray, labels_img: np.ndarray, mesh_edges: MeshEdges):
    """Sub-pixel edge points of one render, camera frame.

    Returns uv (N, 2), gradient unit (N, 2), xyz (N, 3), labels (N,), and for outline points on a
    face seen edge-on: the far end's xyz (N, 3) and that face's normal (N, 3) (NaN / 0 elsewhere).
    Such a face turns visible or hidden with the slightest slip, and the outline jumps between its
    near and far edge; the device picks the right one for the pose it tests.
    """
    # only the rendered rectangle (plus a margin for the filters) can hold edges: work on it alone
    h_full, w_full = result.gray.shape
    rows, cols = result.content
    v0, v1 = max((rows.start or 0) - _CROP_MARGIN_PX, 0), min((rows.stop or h_full) + _CROP_MARGIN_PX, h_full)
    u0, u1 = max((cols.start or 0) - _CROP_MARGIN_PX, 0), min((cols.stop or w_full) + _CROP_MARGIN_PX, w_full)
    offset = np.array([u0, v0], dtype=np.float64)
    labels_img = labels_img[v0:v1, u0:u1]
    radiance = result.gray[v0:v1, u0:u1] * np.float32(FULL_SCALE_GREY)
    img = smoothed(radiance)
    edges = cv2.Canny(np.clip(img, 0, 255).astype(np.uint8), *_CANNY, L2gradient=True)
    gu = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gv = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    v, u = np.nonzero(edges)
    g = np.stack([gu[v, u], gv[v, u]], 1).astype(np.float64)
    mag = np.linalg.norm(g, axis=1)
    keep = mag > 1e-6
    u, v, g = u[keep], v[keep], g[keep] / mag[keep, None]
    uv = np.stack([u, v], 1).astype(np.float64)
    t, _ = edge_offsets(img, uv, g, search_px=1.5, polarity=np.ones(len(uv)))
    ok = np.isfinite(t)
    uv, g = uv[ok] + t[ok, None] * g[ok], g[ok]
    # the surface on the near side of the edge: smallest positive depth around the point
    crop_depth = result.depth_mm[v0:v1, u0:u1]
    depth = np.where(crop_depth > 0, crop_depth, np.inf).astype(np.float32)
    near = cv2.erode(depth, np.ones((5, 5), np.uint8))
    iu, iv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (iu >= 0) & (iv >= 0) & (iu < depth.shape[1]) & (iv < depth.shape[0])
    uv, g, iu, iv = uv[inside], g[inside], iu[inside], iv[inside]
    z = near_z = near[iv, iu]
    # exact depth: the front-most mesh edge sample within 1 px of the image edge
    from scipy.spatial import cKDTree

    s_uv, s_xyz, s_sil, s_edge_on = mesh_edges.samples(camera, cam_T_obj)
    dist, idx = cKDTree(s_uv - offset).query(uv, k=16, distance_upper_bound=1.0)
    hit = np.isfinite(dist)
    idx = np.minimum(idx, len(s_xyz) - 1)
    s_z = np.where(hit, s_xyz[idx, 2], np.inf)
    # an edge against the background is the outline: the nearest silhouette edge (a grazing face can
    # put a nearer crease within a pixel of it); an edge inside the part is the front-most edge that
    # the depth buffer does not hide
    side = np.round(g * 2).astype(int)
    h, w = depth.shape
    out_u, out_v = np.clip(iu - side[:, 0], 0, w - 1), np.clip(iv - side[:, 1], 0, h - 1)
    in_u, in_v = np.clip(iu + side[:, 0], 0, w - 1), np.clip(iv + side[:, 1], 0, h - 1)
    outer = ~np.isfinite(depth[out_v, out_u]) | ~np.isfinite(depth[in_v, in_u])
    sil_dist = np.where(hit & s_sil[idx], dist, np.inf)
    best_sil = np.argmin(sil_dist, axis=1)
    z_outline = np.where(np.isfinite(sil_dist.min(axis=1)), s_z[np.arange(len(z)), best_sil], np.inf)
    near_all = s_z.min(axis=1)
    far_all = np.max(np.where(np.isfinite(s_z), s_z, -np.inf), axis=1)
    grazing = np.where(hit[..., None], s_edge_on[idx], 0.0)
    has_grazing = np.any(np.abs(grazing).sum(axis=2) > 0, axis=1)
    flip_normal = grazing[np.arange(len(z)), np.argmax(np.abs(grazing).sum(axis=2), axis=1)]
    flips = outer & has_grazing & (far_all - near_all > 0.2)
    z_outline = np.where(flips, near_all, z_outline)
    s_z = np.where(s_z <= z[:, None] + 1.5, s_z, np.inf)
    z_inner = s_z.min(axis=1)
    # where edges at different depths meet (a pin leaving the body) the edge has no single depth: drop
    deepest = np.max(np.where(np.isfinite(s_z), s_z, -np.inf), axis=1)
    ambiguous = ~outer & np.isfinite(z_inner) & (deepest - z_inner > 1.0)
    z = np.where(outer & np.isfinite(z_outline), z_outline, np.where(ambiguous, np.inf, z_inner))
    # no mesh edge within a pixel: a shading edge on a curved surface (a round lead under coaxial
    # light darkens well inside its outline); it lies on the surface under the pixel
    shading = ~hit.any(axis=1)
    z = np.where(shading, np.where(np.isfinite(depth[iv, iu]), depth[iv, iu], near_z), z)
    finite = np.isfinite(z)
    uv, g, iu, iv, z = uv[finite], g[finite], iu[finite], iv[finite], z[finite]
    z_far = np.where(flips, far_all, np.nan)[finite]
    flip_normal = np.where(flips[:, None], flip_normal, 0.0)[finite]
    # label of the near surface: the pixel on either side of the edge with the smaller depth
    side = np.sign(g).astype(int)
    a_u, a_v = np.clip(iu + 2 * side[:, 0], 0, depth.shape[1] - 1), np.clip(iv + 2 * side[:, 1], 0, depth.shape[0] - 1)
    b_u, b_v = np.clip(iu - 2 * side[:, 0], 0, depth.shape[1] - 1), np.clip(iv - 2 * side[:, 1], 0, depth.shape[0] - 1)
    use_a = depth[a_v, a_u] <= depth[b_v, b_u]
    lab = np.where(use_a, labels_img[a_v, a_u], labels_img[b_v, b_u])
    # where a pin leaves the body the edge bends through both: such junction points fit neither
    lo = cv2.erode(np.where(labels_img >= 0, labels_img, 1 << 20).astype(np.float32), np.ones((5, 5), np.uint8))
    hi = cv2.dilate(labels_img.astype(np.float32), np.ones((5, 5), np.uint8))
    lab = np.where(lo[iv, iu] != hi[iv, iu], -1, lab)
    uv = uv + offset
    ideal = camera.undistort_pixels(uv)
    rays = np.stack([(ideal[:, 0] - camera.K[0, 2]) / camera.K[0, 0], (ideal[:, 1] - camera.K[1, 2]) / camera.K[1, 1],
                     np.ones(len(ideal))], 1)
    return uv, g, rays * z[:, None], lab, rays * z_far[:, None], flip_normal


def _thin(uv: np.ndarray, spacing_px: float) -> np.ndarray:
    """Indices of one point per ``spacing_px`` grid cell (the first in order)."""
    cells = np.floor(uv / spacing_px).astype(np.int64)
    _, first = np.unique(cells[:, 0] * 1_000_003 + cells[:, 1], return_index=True)
    return np.sort(first)


def _thin_to(uv: np.ndarray, spacing_px: float, budget: int) -> tuple[np.ndarray, float]:
    """(indices, spacing): ``_thin`` at ``spacing_px``, or sparser (by 1.25 steps) until ``budget`` at most remain."""
    kept = _thin(uv, spacing_px)
    while len(kept) > budget:
        spacing_px *= 1.25
        kept = _thin(uv, spacing_px)
    return kept, spacing_px


def build_templates(
    part: PartMesh,
    camera,
    cam_T_g: np.ndarray,
    g_T_obj_nominal: np.ndarray,
    angles_deg: np.ndarray,
    *,
    lighting: Lighting,
    pin_pose_length_mm: float = 5.0,
    pin_search_length_mm: float = 1.5,
    renderer: Renderer | None = None,
) -> TemplateSet:
    """Render and extract one template per angle (rotation about the closing axis, degrees): its edge points
    one per 2 px, or sparser where all templates would hold more than the device runs in its cycle."""
    own = renderer is None
    renderer = renderer or Renderer(camera)
    pts, tans, labs, refine, fars, flips, offsets = [], [], [], [], [], [], [0]
    keys = [(lv, whole) for lv in SEARCH_LEVELS for whole in (False, True)]
    level_index = {key: [] for key in keys}
    level_offsets = {key: [0] for key in keys}
    pins = {p.index: p for p in part.pins}
    mesh_edges = MeshEdges(part)
    # what the device runs within its cycle, shared by the templates
    budget = min(MAX_TEMPLATE_POINTS, SYMBOL_LIMITS["N"] // max(len(angles_deg), 1))
    search_budget = SYMBOL_LIMITS["M"] // max(len(angles_deg), 1)
    try:
        for angle in angles_deg:
            g_T_obj = T.in_hand_offset(0.0, 0.0, np.radians(angle)) @ g_T_obj_nominal
            cam_T_obj = cam_T_g @ g_T_obj
            result = renderer.render([RenderItem(part, cam_T_obj)], lighting=lighting)
            uv, g, x_cam, lab, far_cam, flip_cam = edge_points(
                result, camera, cam_T_obj, result.label_image(0, part.face_labels), mesh_edges
            )
            obj_T_cam = T.invert(cam_T_obj)
            x_obj = T.apply(obj_T_cam, x_cam)
            far_obj = T.apply(obj_T_cam, far_cam)
            flip_obj = T.rotate_vectors(obj_T_cam, flip_cam)
            keep = np.flatnonzero(lab >= 0)
            kept, spacing = _thin_to(uv[keep], 2.0, budget)  # sparser for a detailed outline (a 16-way terminal block)
            order = keep[kept]
            uv, g, x_obj, lab, far_obj, flip_obj = uv[order], g[order], x_obj[order], lab[order], far_obj[order], flip_obj[order]
            stable = np.ones(len(lab), dtype=bool)
            searchable = np.ones(len(lab), dtype=bool)
            for k, pin in pins.items():
                along = (x_obj - pin.base_mm) @ pin.axis
                stable &= ~((lab == k) & (along > pin_pose_length_mm))
                searchable &= ~((lab == k) & (along > pin_search_length_mm))
            tangent_cam = np.stack([-g[:, 1], g[:, 0], np.zeros(len(g))], 1)
            tans.append(T.rotate_vectors(obj_T_cam, tangent_cam))
            pts.append(x_obj)
            fars.append(far_obj)
            flips.append(flip_obj)
            labs.append(lab.astype(np.int16))
            refine.append(stable.astype(np.uint8))
            for lv in SEARCH_LEVELS:
                # the first search sees pins only near their base: a bent lead must not steer the pose
                rows_lv = np.flatnonzero(searchable)
                selections = {(lv, False): rows_lv[_thin_to(uv[searchable], spacing * 2**lv, search_budget)[0]],
                              (lv, True): _thin_to(uv, spacing * 2**lv, search_budget)[0]}
                for key, sel in selections.items():
                    level_index[key].append(sel + offsets[-1])
                    level_offsets[key].append(level_offsets[key][-1] + len(sel))
            offsets.append(offsets[-1] + len(x_obj))
    finally:
        if own:
            renderer.close()
    return TemplateSet(
        angles_deg=np.asarray(angles_deg, dtype=np.float64),
        points_obj=np.concatenate(pts).astype(np.float32),
        far_points_obj=np.concatenate(fars).astype(np.float32),
        flip_normals_obj=np.concatenate(flips).astype(np.float32),
        tangents_obj=np.concatenate(tans).astype(np.float32),
        labels=np.concatenate(labs),
        refine=np.concatenate(refine),
        offsets=np.asarray(offsets, dtype=np.int64),
        search_rows={key: (np.concatenate(level_index[key]).astype(np.int64),
                           np.asarray(level_offsets[key], dtype=np.int64)) for key in keys},
    )
