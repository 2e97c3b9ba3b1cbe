"""Vendor-like meshes of KiCad models: the segmentation test for CAD tessellated by someone else.

Integrators get meshes from the component maker, not KiCad STEP: one merged
mesh (no solids), a few thousand triangles, long thin triangles across flat
faces, noise, any unit.  ``vendor_model`` makes such a mesh from a KiCad STEP
model and keeps the KiCad labels as the truth:

1. the STEP meshed again with wide tolerances (cascadio: linear 0.05-0.5 mm,
   angular 0.6-1.2 rad), its solids labelled by the usual rule (``labels``) -
   the truth, on a mesh that still has its solids;
2. that mesh "exported by a vendor": vertices snapped to a grid of 0.05-0.2 mm
   and merged (solids fused where they touch, small features collapsed, long
   triangles kept), Gaussian vertex noise (0.003-0.015 mm), turned about z by
   any angle and shifted in x-y by up to 40 mm, written as binary PLY or STL
   in mm, m or inches, and read back through ``read_cad`` with the unit the
   integrator would give;
3. a fixed labelled cloud on the vendor mesh: each point takes the label of
   the nearest of 200,000 labelled points on the truth mesh (moved the same way).

The board plane stays at z = 0 and the leads along -z: the network's frame (a
model in another orientation must be turned first, as for any CAD).  Every
draw is seeded by the model name, so the set is the same on every machine.
"""

from __future__ import annotations

import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.core.errors import UserError
from setup_tools.cad.loading import UNITS_MM, connected_pieces, read_cad
from setup_tools.cad.mesh import PLASTIC, UNLABELLED, PartMesh
from setup_tools.segmentation.labels import cad_pin_labels, point_instances
from setup_tools.segmentation.sampling import sample_surface

TRUTH_POINTS = 200_000


@dataclass(frozen=True)
class VendorModel:
    """A vendor-like mesh (mm, placed) with its labelled cloud and the truth's pin count."""

    name: str
    part: PartMesh
    cloud: dict  # points_mm (N, 3), normals, instance (N,) int32, face_index (N,) int64
    pin_count: int
    labelled: bool
    recipe: dict  # the draws, for the record

    def to_npz(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, vertices_mm=self.part.vertices_mm, faces=self.part.faces, pin_count=self.pin_count,
                            labelled=self.labelled, recipe=np.array(repr(self.recipe)),
                            **{f"cloud_{k}": v for k, v in self.cloud.items()})

    @classmethod
    def from_npz(cls, path: Path) -> VendorModel:
        d = np.load(path)
        n = len(d["faces"])
        part = PartMesh(path.stem, d["vertices_mm"], d["faces"], np.full(n, UNLABELLED), np.full(n, PLASTIC))
        cloud = {k[6:]: d[k] for k in d.files if k.startswith("cloud_")}
        return cls(path.stem, part, cloud, int(d["pin_count"]), bool(d["labelled"]), {"recipe": str(d["recipe"])})


def vendor_model(step_path: Path, *, points: int = 4096, cache_dir: Path | None = None, library: str = "") -> VendorModel:
    """The vendor-like version of one KiCad STEP model (see the module docstring), cached as .npz when
    ``cache_dir`` is given (``cache_dir/vendor/<library>/<model>.npz``)."""
    cached = None if cache_dir is None else Path(cache_dir) / "vendor" / library / f"{step_path.stem}.npz"
    if cached is not None and cached.exists():
        return VendorModel.from_npz(cached)
    rng = np.random.default_rng(zlib.crc32(step_path.stem.encode()))
    recipe = {"tol_linear_mm": round(float(rng.uniform(0.05, 0.5)), 3),
              "tol_angular_rad": round(float(rng.uniform(0.6, 1.2)), 3),
              "grid_mm": round(float(rng.uniform(0.05, 0.2)), 3),
              "noise_mm": round(float(rng.uniform(0.003, 0.015)), 4),
              "turn_deg": round(float(rng.uniform(0.0, 360.0)), 2),
              "shift_mm": [round(float(x), 2) for x in rng.uniform(-40.0, 40.0, 2)],
              "format": str(rng.choice(["ply", "stl"])), "units": str(rng.choice(list(UNITS_MM)))}
    truth = _coarse_step(step_path, recipe["tol_linear_mm"], recipe["tol_angular_rad"])
    face_instance, cut_z, unexplained = cad_pin_labels(truth)
    placement = _placement(recipe["turn_deg"], recipe["shift_mm"])
    vertices = cluster_vertices(truth.vertices_mm, recipe["grid_mm"])
    vertices = vertices + rng.normal(0.0, recipe["noise_mm"], vertices.shape)
    faces = truth.faces
    vendor = _round_trip(step_path.stem, vertices @ placement[:3, :3].T + placement[:3, 3], faces,
                         recipe["format"], recipe["units"])
    truth_points, _, truth_face = sample_surface(truth.vertices_mm, truth.faces, TRUTH_POINTS, rng=rng)
    truth_instance = point_instances(face_instance, cut_z, truth_face, truth_points)
    from scipy.spatial import cKDTree

    xyz, normals, face_index = sample_surface(vendor.vertices_mm, vendor.faces, points, rng=rng)
    _, nearest = cKDTree(truth_points @ placement[:3, :3].T + placement[:3, 3]).query(xyz)
    cloud = {"points_mm": xyz, "normals": normals, "instance": truth_instance[nearest].astype(np.int32),
             "face_index": face_index}
    model = VendorModel(step_path.stem, vendor, cloud, int(face_instance.max(initial=0)), unexplained == 0.0, recipe)
    if cached is not None:
        model.to_npz(cached)
    return model


def _coarse_step(path: Path, tol_linear_mm: float, tol_angular_rad: float) -> PartMesh:
    """The STEP meshed with the given tolerances, one face group per solid (as ``read_cad`` gives)."""
    import cascadio

    try:
        glb = cascadio.load(path.read_bytes(), file_type="step", tol_linear=tol_linear_mm, tol_angular=tol_angular_rad)
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not glb:
        raise UserError(f"{path}: not a readable STEP file")
    with tempfile.TemporaryDirectory() as tmp:
        glb_path = Path(tmp) / f"{path.stem}.glb"
        glb_path.write_bytes(glb)
        part = read_cad(glb_path).part
    groups = np.zeros(len(part.faces), dtype=np.int32) if part.face_groups is None else part.face_groups
    solids = np.zeros(len(part.faces), dtype=np.int32)
    count = 0
    for g in np.unique(groups):
        sel = np.flatnonzero(groups == g)
        pieces = connected_pieces(part.vertices_mm, part.faces[sel])
        solids[sel] = pieces + count
        count += int(pieces.max()) + 1
    return PartMesh(path.stem, part.vertices_mm, part.faces, part.face_labels, part.face_materials, face_groups=solids)


def cluster_vertices(vertices_mm: np.ndarray, grid_mm: float) -> np.ndarray:
    """(V, 3) every vertex moved to the mean of the vertices in its ``grid_mm`` cell: a clustering decimation
    (faces whose corners meet become zero-area, and the loader drops them)."""
    key = np.floor(vertices_mm / grid_mm).astype(np.int64)
    _, cell = np.unique(key, axis=0, return_inverse=True)
    cell = cell.reshape(-1)
    mean = np.zeros((int(cell.max()) + 1, 3))
    np.add.at(mean, cell, vertices_mm)
    return (mean / np.bincount(cell)[:, None])[cell]


def _placement(turn_deg: float, shift_mm) -> np.ndarray:
    """4x4: a turn about z, then a shift in x-y (the board plane and the lead direction kept)."""
    from service.core import transforms as T

    m = T.rot_z(np.radians(turn_deg))
    m[:2, 3] = shift_mm
    return m


def _round_trip(name: str, vertices_mm: np.ndarray, faces: np.ndarray, fmt: str, units: str) -> PartMesh:
    """The mesh written as one PLY / STL in ``units`` and read back in mm (duplicates merged, zero-area
    triangles dropped by the loader, as for any integrator's file)."""
    from setup_tools.cad.export import export_mesh

    n = len(faces)
    part = PartMesh(name, vertices_mm / UNITS_MM[units], faces, np.full(n, UNLABELLED), np.full(n, PLASTIC))
    with tempfile.TemporaryDirectory() as tmp:
        path = export_mesh(part, Path(tmp) / f"{name}.{fmt}")
        return read_cad(path, units=units).part
