"""Pin-labelled faces -> one region per lead, by cross-sections along the leads (z).

Connected components of the pin faces are not enough on a vendor mesh: a body
bottom or a shell the network labels pin joins every lead it touches into one
"pin".  Leads are told apart by geometry instead.  Leads hang along -z (the
KiCad frame the network works in); the pin faces are cut into horizontal slabs
``slab_mm`` thick, and in each slab the faces that share a corner (corners
closer than ``touch_mm`` count as shared: an exporter's cracks) are one
cluster: a cross-section of one lead is one cluster, two leads are two, unless
something joins them.  Going up from the lowest slab:

* a **narrow** cluster (fits in a ``max_width_mm`` square, the label rule's
  lead width) continues the one lead it touches below, or starts a new lead
  (a shorter lead's tip), or continues a lead that stopped at most ``gap_mm``
  below it right under it (a lead the network left a gap in);
* a **wide** cluster, one touching two leads, or one on top of such a region
  is body: the leads below it end there and none of them is joined to another.

The result labels each face by the slab its centre lies in.  Faces must be
small (a face spanning a wide region would hide it): ``instances`` cuts them
before voting.
"""

from __future__ import annotations

import numpy as np

from setup_tools.segmentation.labels import LEAD_MAX_WIDTH_MM

_ANGLES_RAD = np.radians(np.arange(0.0, 90.0, 7.5))  # rectangle orientations tried for the width test


def split_leads(vertices: np.ndarray, faces: np.ndarray, *, slab_mm: float = 0.25, touch_mm: float = 0.05,
                max_width_mm: float = LEAD_MAX_WIDTH_MM, gap_mm: float = 1.0, cell_mm: float = 0.1) -> np.ndarray:
    """(F,) int32 lead number 1..L per face of the pin faces ``faces`` (into ``vertices``, mm, object
    frame), 0 for faces that belong to no lead (see the module docstring)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not len(faces):
        return np.zeros(0, dtype=np.int32)
    tri = vertices[faces]
    centre = tri.mean(axis=1)
    z0 = float(tri[:, :, 2].min())
    lo = np.floor((tri[:, :, 2].min(axis=1) - z0) / slab_mm).astype(np.int64)
    hi = np.floor((tri[:, :, 2].max(axis=1) - z0) / slab_mm).astype(np.int64)
    # one entry per (face, slab it overlaps), faces in order, slabs ascending within a face
    span = hi - lo + 1
    face_of = np.repeat(np.arange(len(faces)), span)
    first = np.cumsum(span) - span
    slab_of = lo[face_of] + np.arange(len(face_of)) - first[face_of]
    # clusters within each slab: faces there that share a corner (corners closer than ``touch_mm`` are one,
    # so a lead drawn as touching solids stays one lead); a corner per slab is a node joining its faces
    corner = _touching(vertices, faces, touch_mm)[faces[face_of]]
    key = np.unique(slab_of[:, None] * (int(corner.max()) + 1) + corner, return_inverse=True)[1].reshape(-1)
    n = len(face_of)
    graph = coo_matrix((np.ones(3 * n), (np.repeat(np.arange(n), 3), n + key)), shape=(n + key.max() + 1,) * 2)
    node = np.unique(connected_components(graph, directed=False)[1][:n], return_inverse=True)[1].reshape(-1)
    xy = centre[face_of, :2]
    nodes = int(node.max()) + 1
    node_slab = np.zeros(nodes, dtype=np.int64)
    node_slab[node] = slab_of
    # the width test on a grid of cells per cluster rather than every face
    grid = np.floor((xy - xy.min(axis=0)) / cell_mm).astype(np.int64)
    _, first_entry = np.unique((node * (grid[:, 0].max() + 1) + grid[:, 0]) * (grid[:, 1].max() + 1) + grid[:, 1],
                               return_index=True)
    narrow = fits_square(xy[first_entry], node[first_entry], nodes, max_width_mm)
    # links between clusters of neighbouring slabs: the same face in both
    step = np.flatnonzero(face_of[1:] == face_of[:-1])
    links = np.unique(np.column_stack([node[step], node[step + 1]]), axis=0)
    below = {}
    for a, b in links:
        if a != b:
            below.setdefault(int(b), []).append(int(a))
    node_xy = np.zeros((nodes, 2))
    np.add.at(node_xy, node, xy)
    node_xy /= np.bincount(node, minlength=nodes)[:, None]
    label = _grow(np.argsort(node_slab, kind="stable"), node_slab, narrow, below, node_xy,
                  gap_slabs=round(gap_mm / slab_mm), reach_mm=max_width_mm / 2)
    own = np.flatnonzero(slab_of == np.floor((centre[face_of, 2] - z0) / slab_mm))  # the slab of the centre
    out = np.zeros(len(faces), dtype=np.int32)
    out[face_of[own]] = label[node[own]]
    return out


def fits_square(xy: np.ndarray, node: np.ndarray, nodes: int, width_mm: float) -> np.ndarray:
    """(nodes,) bool: the points of each node fit in a ``width_mm`` square in some orientation."""
    order = np.argsort(node, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(node[order]) != 0])
    fits = np.zeros(nodes, dtype=bool)
    for a in _ANGLES_RAD:
        u = xy[order] @ np.array([np.cos(a), np.sin(a)])
        v = xy[order] @ np.array([-np.sin(a), np.cos(a)])
        wu = np.maximum.reduceat(u, starts) - np.minimum.reduceat(u, starts)
        wv = np.maximum.reduceat(v, starts) - np.minimum.reduceat(v, starts)
        fits[node[order][starts]] |= (wu <= width_mm) & (wv <= width_mm)
    return fits


def _grow(order, node_slab, narrow, below, node_xy, *, gap_slabs: int, reach_mm: float) -> np.ndarray:
    """(nodes,) lead number per cluster (0 body), clusters taken bottom-up (see the module docstring)."""
    label = np.zeros(len(node_slab), dtype=np.int32)
    body = np.zeros(len(node_slab), dtype=bool)
    top = {}  # lead -> (slab, xy) of its highest cluster so far, while it may still go on
    leads_made = 0
    for c in order:
        under = below.get(int(c), [])
        leads = {int(label[b]) for b in under if not body[b]}
        if not narrow[c] or any(body[b] for b in under) or len(leads) > 1:
            body[c] = True
            for lead in leads:
                top.pop(lead, None)  # ended under a body region: never continued across a gap
            continue
        s = int(node_slab[c])
        if leads:
            lead = leads.pop()
        else:
            near = [k for k, (ts, xy) in top.items()
                    if s - gap_slabs <= ts < s - 1 and np.linalg.norm(xy - node_xy[c]) <= reach_mm]
            if near:
                lead = min(near, key=lambda k: np.linalg.norm(top[k][1] - node_xy[c]))
            else:
                leads_made += 1
                lead = leads_made
        label[c] = lead
        top[lead] = (s, node_xy[c])
    return label


def _touching(vertices: np.ndarray, faces: np.ndarray, gap_mm: float) -> np.ndarray:
    """(V,) group per vertex: the corners of ``faces`` closer than ``gap_mm`` (or equal) share a group."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    used = np.unique(faces)
    pairs = cKDTree(vertices[used]).query_pairs(gap_mm, output_type="ndarray")
    n = len(used)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    group = np.zeros(len(vertices), dtype=np.int64)
    group[used] = connected_components(graph, directed=False)[1]
    return group
