"""Points on a mesh surface, the network's input frame, and the neighbour graph it is given.

Network frame (what training and inference share): object-frame millimetres,
x and y centred on the middle of the x-y bounding box, z kept (the board plane
z = 0 and the leads' -z direction are part of what the net learns), all
divided by ``SCALE_MM``.  Features per point: the 3 coordinates and the unit
face normal (6 channels).  The neighbour graph is the ``K`` nearest points in
that frame (the point itself included), computed here with a KD-tree, not in
the net.
"""

from __future__ import annotations

import numpy as np

SCALE_MM = 10.0
K = 16


def sample_surface(vertices_mm: np.ndarray, faces: np.ndarray, count: int, *, rng: np.random.Generator):
    """``count`` points uniform over the surface area.

    Returns (points (N, 3) mm, normals (N, 3) unit face normals, face_index (N,) int64).
    """
    a, b, c = (vertices_mm[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    if not np.any(area > 0):
        raise ValueError("mesh has no area to sample")
    face_index = rng.choice(len(faces), size=count, p=area / area.sum())
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)
    u, w = 1.0 - s, s * r2  # barycentric weights of a and c
    points = u[:, None] * a[face_index] + (1.0 - u - w)[:, None] * b[face_index] + w[:, None] * c[face_index]
    normals = cross[face_index] / np.maximum(area[face_index], 1e-30)[:, None]
    return points, normals, face_index


def network_frame(points_mm: np.ndarray) -> np.ndarray:
    """(N, 3) float32 points in the network frame (see the module docstring)."""
    lo, hi = points_mm.min(axis=0), points_mm.max(axis=0)
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    return ((points_mm - centre) / SCALE_MM).astype(np.float32)


def knn_graph(points: np.ndarray, *, k: int = K) -> np.ndarray:
    """(N, k) int64 indices of each point's k nearest points (itself first)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=min(k, len(points)))
    return idx.astype(np.int64).reshape(len(points), -1)


def network_input(points_mm: np.ndarray, normals: np.ndarray, *, k: int = K) -> tuple[np.ndarray, np.ndarray]:
    """(features (N, 6) float32, neighbours (N, k) int64) for one cloud in the object frame."""
    xyz = network_frame(points_mm)
    return np.hstack([xyz, normals.astype(np.float32)]), knn_graph(xyz, k=k)
