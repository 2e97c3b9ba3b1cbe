"""Segmentation of vendor-like meshes (issue 15): one merged mesh, few long triangles, no solids.

The shipped ONNX network runs on every mesh here.  Each test asks for the exact pin count and that no
pin spans two leads (all its faces around one true lead).
"""


import numpy as np
import pytest

from setup_tools.cad.export import export_mesh
from setup_tools.cad.loading import read_cad
from setup_tools.cad.mesh import PLASTIC, UNLABELLED, PartMesh
from setup_tools.parts import make_part
from setup_tools.segmentation.dataset import KICAD_ROOT
from setup_tools.segmentation.instances import segment_part
from setup_tools.segmentation.vendor import cluster_vertices, vendor_model

needs_kicad = pytest.mark.skipif(not KICAD_ROOT.is_dir(), reason="kicad-packages3d not installed (make kicad-models)")


def merged_part(name, body_lo, body_hi, leads_xy, *, side_mm, depth_mm):
    """A box body on square leads as one merged mesh, its bottom triangulated from lead hole to lead hole
    (Delaunay over the leads' top corners and the body's corners: long triangles whose corners all lie on
    leads, the way exporters fill a flat face), the leads' tops left open into it."""
    import trimesh
    from scipy.spatial import Delaunay

    z0 = body_lo[2]
    body = trimesh.creation.box(bounds=[body_lo, body_hi])
    pieces = [(body.vertices, body.faces[~(body.vertices[body.faces][:, :, 2] <= z0 + 1e-9).all(axis=1)])]
    corners, owner = [], []
    for k, (x, y) in enumerate(leads_xy):
        h = side_mm / 2
        lead = trimesh.creation.box(bounds=[(x - h, y - h, z0 - depth_mm), (x + h, y + h, z0)])
        top = (lead.vertices[lead.faces][:, :, 2] >= z0 - 1e-9).all(axis=1)
        pieces.append((lead.vertices, lead.faces[~top]))
        corners += [(x + dx, y + dy) for dx in (-h, h) for dy in (-h, h)]
        owner += [k] * 4
    corners += [(body_lo[0], body_lo[1]), (body_hi[0], body_lo[1]), (body_hi[0], body_hi[1]), (body_lo[0], body_hi[1])]
    owner = np.array(owner + [-1] * 4)
    tri = Delaunay(np.array(corners)).simplices
    inside_a_lead = (owner[tri] == owner[tri[:, :1]]).all(axis=1) & (owner[tri[:, 0]] >= 0)
    plate = np.column_stack([np.array(corners), np.full(len(corners), z0)])
    pieces.append((plate, tri[~inside_a_lead][:, ::-1]))  # facing down
    offsets = np.cumsum([0] + [len(v) for v, _ in pieces[:-1]])
    vertices = np.concatenate([v for v, _ in pieces])
    faces = np.concatenate([f + o for (_, f), o in zip(pieces, offsets)])
    unique, inverse = np.unique(np.round(vertices, 9), axis=0, return_inverse=True)  # merged: shared corners
    n = len(faces)
    return PartMesh(name, unique, inverse.reshape(-1)[faces], np.full(n, UNLABELLED), np.full(n, PLASTIC))


def assert_one_pin_per_lead(seg, leads_xy, *, reach_mm):
    """Exactly one pin per lead, and every face of a pin within ``reach_mm`` (x-y) of its lead's axis."""
    leads_xy = np.asarray(leads_xy, dtype=float)
    assert len(seg.pins) == len(leads_xy)
    owners = []
    for pin in seg.pins:
        f = seg.part.faces[seg.part.face_labels == pin.index]
        centre = seg.part.vertices_mm[f].mean(axis=1)[:, :2]
        distance = np.linalg.norm(centre[:, None] - leads_xy[None], axis=2)
        nearest = distance.argmin(axis=1)
        assert np.all(nearest == nearest[0]), f"pin {pin.index} spans leads {sorted(set(nearest.tolist()))}"
        assert distance[:, nearest[0]].max() <= reach_mm
        owners.append(int(nearest[0]))
    assert sorted(owners) == list(range(len(leads_xy)))


def test_coarse_dsub_with_leads_joined_through_a_long_triangle_bottom():
    pitch, row = 2.77, 2.84
    leads = [(i * pitch, row / 2) for i in range(5)] + [(pitch / 2 + i * pitch, -row / 2) for i in range(4)]
    part = merged_part("dsub_like", (-5.0, -3.5, 0.0), (16.0, 3.5, 6.0), leads, side_mm=0.9, depth_mm=3.5)
    assert len(part.faces) < 200  # a coarse vendor mesh: no face smaller than it has to be
    seg = segment_part(part)
    assert_one_pin_per_lead(seg, leads, reach_mm=1.2)  # bits of the bottom right at a lead may go with it
    assert all(abs(p.length_mm - 3.5) < 0.6 for p in seg.pins)


def test_box_capacitor_with_few_triangles():
    leads = [(-2.5, 0.0), (2.5, 0.0)]
    part = merged_part("box_cap", (-3.6, -1.25, 0.0), (3.6, 1.25, 6.5), leads, side_mm=0.6, depth_mm=4.0)
    assert len(part.faces) < 50
    seg = segment_part(part)
    assert_one_pin_per_lead(seg, leads, reach_mm=0.7)
    assert all(abs(p.diameter_mm - 0.6) < 0.15 for p in seg.pins)


def test_decimated_noisy_header_through_a_ply_in_inches(tmp_path):
    """A 2x5 header merged, vertices clustered on a 0.15 mm grid, noise, turned and shifted, written as a
    PLY in inches and read back with --units in."""
    rng = np.random.default_rng(3)
    truth = make_part("header_2x5")
    vertices = cluster_vertices(truth.vertices_mm, 0.15) + rng.normal(0, 0.01, truth.vertices_mm.shape)
    c, s = np.cos(0.7), np.sin(0.7)
    turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    shift = np.array([12.0, -30.0, 0.0])
    n = len(truth.faces)
    inches = PartMesh("header_vendor", (vertices @ turn.T + shift) / 25.4, truth.faces, np.full(n, UNLABELLED),
                      np.full(n, PLASTIC))
    part = read_cad(export_mesh(inches, tmp_path / "header_vendor.ply"), units="in").part
    assert part.face_groups is None  # one merged mesh
    seg = segment_part(part)
    leads = np.array([p.tip_mm for p in truth.pins]) @ turn.T + shift
    assert_one_pin_per_lead(seg, leads[:, :2], reach_mm=0.8)


@needs_kicad
def test_vendor_model_of_a_kicad_step_keeps_its_truth(tmp_path):
    path = KICAD_ROOT / "Connector_PinHeader_2.54mm.3dshapes" / "PinHeader_1x04_P2.54mm_Vertical.step"
    model = vendor_model(path, points=2048, cache_dir=tmp_path, library="Connector_PinHeader_2.54mm")
    assert model.labelled and model.pin_count == 4 and model.part.face_groups is None
    assert np.unique(model.cloud["instance"]).tolist() == [0, 1, 2, 3, 4]
    again = vendor_model(path, cache_dir=tmp_path, library="Connector_PinHeader_2.54mm")  # from the cache
    assert np.array_equal(again.part.faces, model.part.faces)
    seg = segment_part(model.part)
    assert len(seg.pins) == 4
    assert all(p.axis[2] < -0.95 for p in seg.pins)


class UndersideOracle:
    """A stand-in for the network making the vendor D-Sub's mistake: everything at or below the body's
    underside (z <= 0.01 mm) is pin - the underside too, which touches all nine leads."""

    k, points = 16, 2048

    def pin_probability(self, points_mm, normals, *, turns_rad=(0.0,)):
        return (points_mm[:, 2] <= 0.01).astype(np.float64)


def test_a_pin_labelled_underside_ends_the_leads_instead_of_joining_them(monkeypatch):
    from setup_tools.segmentation import instances

    pitch, row = 2.77, 2.84
    leads = [(i * pitch, row / 2) for i in range(5)] + [(pitch / 2 + i * pitch, -row / 2) for i in range(4)]
    part = merged_part("dsub_like", (-5.0, -3.5, 0.0), (16.0, 3.5, 6.0), leads, side_mm=0.9, depth_mm=3.5)
    monkeypatch.setattr(instances, "load_net", lambda _path: UndersideOracle())
    seg = segment_part(part)
    assert_one_pin_per_lead(seg, leads, reach_mm=1.2)
    assert all(abs(p.length_mm - 3.5) < 0.3 for p in seg.pins)
    underside = seg.part.vertices_mm[seg.part.faces].mean(axis=1)
    wide = (np.abs(underside[:, 2]) < 1e-6) & (np.abs(underside[:, 0] - 5.5) > 7.0)  # far from every lead
    assert np.all(seg.part.face_labels[wide] == 0)  # the underside went back to the body


def test_a_jogged_lead_gets_a_positive_width(tmp_path):
    """A TO-220-11's staggered leads jog out of line: fitted with a slanted axis, one lead's opposite sides sat on
    the wrong side of it and its width came out -0.72 mm, which crashed the build in OpenCV's remap."""
    path = KICAD_ROOT / "Package_TO_SOT_THT.3dshapes" / "TO-220-11_P3.4x5.08mm_StaggerOdd_Lead4.85mm_Vertical.step"
    model = vendor_model(path, cache_dir=tmp_path, library="Package_TO_SOT_THT")
    pins = segment_part(model.part).pins
    assert len(pins) == 11 and all(p.diameter_mm > 0.3 for p in pins), [round(p.diameter_mm, 3) for p in pins]


@needs_kicad
def test_a_lead_the_network_misses_is_a_refusal_not_an_uninspected_lead():
    """On the vendor-like mesh of a 2x31 socket the network finds 61 of 62 leads (a warning only before: the
    build went on and that lead was never inspected); the geometry's lead end shows the 62nd, so the
    segmentation is refused in one line that points at --pins."""
    seg = segment_part(vendor_model(KICAD_ROOT / "Connector_PinSocket_2.54mm.3dshapes/PinSocket_2x31_P2.54mm_Vertical.step").part)
    assert len(seg.pins) == 61
    assert "no pin found runs along" in seg.refusal() and "--pins" in seg.refusal()
    assert len(seg.refusal().splitlines()) == 1
