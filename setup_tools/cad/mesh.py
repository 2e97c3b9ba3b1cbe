"""The one mesh type of the workstation: triangles in millimetres with per-face labels and pin truth.

Face labels: ``BODY`` (0) for the component body, ``k >= 1`` for pin ``k``,
``UNLABELLED`` (-1) where nothing is known yet (a plain CAD file before
segmentation).  Materials drive the renderer's shading.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from service.core.transforms import apply, rotate_vectors

BODY = 0
UNLABELLED = -1

# Face materials (uint8), shaded by the renderer.
PLASTIC = 0
METAL = 1
FINGER = 2
MATERIAL_NAMES = {PLASTIC: "plastic", METAL: "metal", FINGER: "finger"}


@dataclass(frozen=True)
class Pin:
    """Ground truth of one lead, object frame, mm.

    ``base_mm`` is where the lead leaves the body (its bend pivot), ``tip_mm``
    its free end; ``diameter_mm`` the lead's width (square leads: the side).
    """

    index: int
    base_mm: np.ndarray
    tip_mm: np.ndarray
    diameter_mm: float

    @property
    def axis(self) -> np.ndarray:
        """Unit vector base -> tip."""
        d = np.asarray(self.tip_mm, dtype=np.float64) - self.base_mm
        return d / np.linalg.norm(d)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.asarray(self.tip_mm) - self.base_mm))

    def holds(self, points_mm: np.ndarray, *, margin_mm: float = 0.05) -> np.ndarray:
        """(N,) bool: which of ``points_mm`` (N, 3) lie inside the lead's cylinder, base to tip, within
        0.75 of its width of the axis (a square lead's corners are at 0.71), ``margin_mm`` more each way."""
        rel = np.asarray(points_mm, dtype=np.float64) - self.base_mm
        t = rel @ self.axis
        radial = np.linalg.norm(rel - t[:, None] * self.axis, axis=1)
        return (t >= -margin_mm) & (t <= self.length_mm + margin_mm) & (radial <= 0.75 * self.diameter_mm + margin_mm)

    def to_dict(self) -> dict:
        return {
            "index": int(self.index),
            "base_mm": [float(x) for x in self.base_mm],
            "tip_mm": [float(x) for x in self.tip_mm],
            "diameter_mm": float(self.diameter_mm),
        }


@dataclass(frozen=True)
class PartMesh:
    """A triangle mesh in the object frame (mm) with labels.

    vertices_mm : (V, 3) float64
    faces : (F, 3) int64, indices into vertices
    face_labels : (F,) int32, BODY / pin index / UNLABELLED
    face_materials : (F,) uint8, PLASTIC / METAL / FINGER
    vertex_normals : (V, 3) float64 unit normals for smooth shading, or None (flat shading)
    pins : ground truth per pin, ordered by index (empty for unlabelled CAD)
    face_groups : (F,) int32, the CAD solid / mesh piece each face came from (STEP keeps
        every lead as its own solid), or None when the source has no such structure
    """

    name: str
    vertices_mm: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray
    face_materials: np.ndarray
    vertex_normals: np.ndarray | None = None
    pins: tuple = field(default_factory=tuple)
    face_groups: np.ndarray | None = None

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices_mm, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices_mm must be (V, 3), got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got shape {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError("faces index outside the vertex array")
        labels = np.ascontiguousarray(self.face_labels, dtype=np.int32)
        mats = np.ascontiguousarray(self.face_materials, dtype=np.uint8)
        if labels.shape != (len(f),) or mats.shape != (len(f),):
            raise ValueError("face_labels and face_materials need one entry per face")
        object.__setattr__(self, "vertices_mm", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "face_labels", labels)
        object.__setattr__(self, "face_materials", mats)
        if self.vertex_normals is not None:
            n = np.ascontiguousarray(self.vertex_normals, dtype=np.float64)
            if n.shape != v.shape:
                raise ValueError("vertex_normals must match vertices_mm")
            object.__setattr__(self, "vertex_normals", n)
        object.__setattr__(self, "pins", tuple(self.pins))
        if self.face_groups is not None:
            g = np.ascontiguousarray(self.face_groups, dtype=np.int32)
            if g.shape != (len(f),):
                raise ValueError("face_groups needs one entry per face")
            object.__setattr__(self, "face_groups", g)

    @property
    def pin_count(self) -> int:
        return len(self.pins)

    def pin(self, index: int) -> Pin:
        for p in self.pins:
            if p.index == index:
                return p
        raise KeyError(f"{self.name} has no pin {index}")

    def face_normals(self) -> np.ndarray:
        """(F, 3) unit normals from the triangle winding (zero for degenerate faces)."""
        a, b, c = (self.vertices_mm[self.faces[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    def bounds_mm(self) -> np.ndarray:
        """(2, 3) min and max corner."""
        return np.stack([self.vertices_mm.min(axis=0), self.vertices_mm.max(axis=0)])

    def transformed(self, a_T_obj: np.ndarray) -> "PartMesh":
        """The mesh moved rigidly into frame a (vertices, normals and pin truth)."""
        pins = tuple(
            replace(p, base_mm=apply(a_T_obj, p.base_mm[None])[0], tip_mm=apply(a_T_obj, p.tip_mm[None])[0])
            for p in self.pins
        )
        normals = None if self.vertex_normals is None else rotate_vectors(a_T_obj, self.vertex_normals)
        return replace(self, vertices_mm=apply(a_T_obj, self.vertices_mm), vertex_normals=normals, pins=pins)

    def submesh(self, face_mask: np.ndarray) -> "PartMesh":
        """The faces selected by a boolean mask, with unused vertices dropped (pins kept)."""
        faces = self.faces[face_mask]
        used, inverse = np.unique(faces, return_inverse=True)
        return replace(
            self,
            vertices_mm=self.vertices_mm[used],
            faces=inverse.reshape(-1, 3),
            face_labels=self.face_labels[face_mask],
            face_materials=self.face_materials[face_mask],
            vertex_normals=None if self.vertex_normals is None else self.vertex_normals[used],
            face_groups=None if self.face_groups is None else self.face_groups[face_mask],
        )


def concatenate(name: str, meshes, pins=()) -> PartMesh:
    """One PartMesh from several (faces re-indexed; normals kept only if every piece has them)."""
    meshes = list(meshes)
    offsets = np.cumsum([0] + [len(m.vertices_mm) for m in meshes[:-1]])
    normals = None
    if all(m.vertex_normals is not None for m in meshes):
        normals = np.concatenate([m.vertex_normals for m in meshes])
    groups = None
    if all(m.face_groups is not None for m in meshes):
        groups = np.concatenate([m.face_groups for m in meshes])
    return PartMesh(
        name=name,
        vertices_mm=np.concatenate([m.vertices_mm for m in meshes]),
        faces=np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
        face_labels=np.concatenate([m.face_labels for m in meshes]),
        face_materials=np.concatenate([m.face_materials for m in meshes]),
        vertex_normals=normals,
        pins=tuple(pins),
        face_groups=groups,
    )
