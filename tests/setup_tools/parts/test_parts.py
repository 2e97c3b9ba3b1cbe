"""Procedural parts: primitives, labels and pin truth, bending, the registry."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from service.core.errors import UserError
from setup_tools.cad.mesh import BODY, METAL, PLASTIC
from setup_tools.parts import PART_NAMES, describe_parts, make_part
from setup_tools.parts import outlines as O
from setup_tools.parts import primitives as P
from setup_tools.parts.bending import PinBend, bend_direction, bend_pins, free_leads

EXPECTED_PINS = {
    "led5mm": 2,
    "header_1x4": 4,
    "header_2x5": 10,
    "dsub9": 9,
    "to220": 3,
    "cap_radial": 2,
    "dip8": 8,
    "to92": 3,
}


@pytest.fixture(scope="module")
def parts():
    return {name: make_part(name) for name in PART_NAMES}


def solid(mesh) -> trimesh.Trimesh:
    """The mesh with coincident corners merged (vertices are duplicated across creases)."""
    return trimesh.Trimesh(mesh.vertices_mm, mesh.faces, process=True)


def assert_closed_outward(mesh):
    s = solid(mesh)
    assert s.is_watertight and s.is_winding_consistent
    assert s.body_count == 1
    assert s.volume > 0  # outward winding
    assert_normals_follow_winding(mesh)


def assert_normals_follow_winding(mesh):
    assert np.allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0)
    corner_dot = np.einsum("fk,fck->fc", mesh.face_normals(), mesh.vertex_normals[mesh.faces])
    assert corner_dot.min() > 0.5


# --- primitives -------------------------------------------------------------


PRIMITIVES = {
    "box": lambda: P.box((0, 0, 0), (1, 2, 3), material=PLASTIC, label=BODY),
    "cylinder": lambda: P.cylinder(1.0, z0=0, z1=2, segments=32, material=PLASTIC, label=BODY),
    "frustum": lambda: P.frustum(1.0, 0.5, z0=0, z1=1, material=PLASTIC, label=BODY),
    "cone": lambda: P.frustum(1.0, 0.0, z0=0, z1=1, material=PLASTIC, label=BODY),
    "square pyramid": lambda: P.frustum(0.3, 0.15, z0=0, z1=1, segments=4, phase_deg=45, material=METAL, label=BODY),
    "dome": lambda: P.dome(2.5, z0=1, z1=8.6, segments=48, rings=12, material=PLASTIC, label=BODY),
    "hemisphere": lambda: P.dome(2.5, z0=1, z1=3.5, material=PLASTIC, label=BODY),
    "extrusion with holes": lambda: P.extrusion(
        O.rounded(O.rectangle((-15, -6), (15, 6)), 0.8, steps_per_corner=4),
        z0=0, z1=1, holes=[O.circle(1.5, 24, center=(dx, 0)) for dx in (-12, 12)], material=METAL, label=BODY,
    ),
    "plate with hole": lambda: P.plate_xz(
        O.rectangle((0, 0), (10, 15)), y0=0, y1=1.3, holes=[O.circle(1.9, 32, center=(5, 12))],
        material=METAL, label=BODY,
    ),
    "square lead": lambda: P.square_lead(base=(1, 2, 0), length=25, side=0.5, label=1),
    "round lead": lambda: P.round_lead(base=(1, 2, 0), length=25, diameter=0.5, label=1),
    "stamped lead": lambda: P.stamped_lead(
        base=(0, 0, 2), length=5, width=0.46, thickness=0.25, shoulder_width=1.52, shoulder_length=2, label=1
    ),
}


@pytest.mark.parametrize("kind", PRIMITIVES)
def test_primitive_is_closed_with_outward_winding(kind):
    assert_closed_outward(PRIMITIVES[kind]())


def test_uncapped_cylinder_is_an_open_tube():
    tube = P.cylinder(1.0, z0=0, z1=2, segments=16, capped=False, material=PLASTIC, label=BODY)
    assert not solid(tube).is_watertight
    assert np.all(np.abs(tube.vertex_normals[:, 2]) < 1e-12)
    assert_normals_follow_winding(tube)


def test_box_is_flat_shaded_and_cylinder_side_smooth():
    b = PRIMITIVES["box"]()
    assert len(b.vertices_mm) == 24  # 4 per face: no vertex shared across a crease
    assert np.isclose(solid(b).volume, 6.0)
    c = PRIMITIVES["cylinder"]()
    # caps: centre + ring each (flat normals); side: one shared ring at each end (smooth around)
    assert len(c.vertices_mm) == 2 * (1 + 32) + 2 * 32
    side = np.abs(c.vertex_normals[:, 2]) < 1e-12
    assert np.allclose(np.linalg.norm(c.vertices_mm[side, :2], axis=1), 1.0)
    assert np.allclose(c.vertex_normals[side, :2], c.vertices_mm[side, :2])  # radial normals
    assert np.ptp(c.vertices_mm[:, 0]) == pytest.approx(2.0, abs=1e-12)  # even segments: x extent is the diameter


def test_triangulate_covers_the_outline_minus_holes():
    outline = np.concatenate([[(0, 0), (4, 0), (4, 2), (0, 2)], O.arc((0, 1), 0.5, 90, -90, 8)])  # a notched end
    holes = [O.circle(0.4, 16, center=(2.5, 1.0)), O.circle(0.3, 12, center=(3.4, 1.0))[::-1]]
    tri = O.triangulate(outline, holes)
    pts = np.concatenate([outline] + holes)
    areas = [O.signed_area(pts[t]) for t in tri]
    assert min(areas) > 0
    assert sum(areas) == pytest.approx(O.signed_area(outline) - sum(abs(O.signed_area(h)) for h in holes))


# --- procedural parts -------------------------------------------------------


def test_every_expected_part_is_registered():
    assert set(EXPECTED_PINS) <= set(PART_NAMES)


@pytest.mark.parametrize("name", PART_NAMES)
def test_labels_groups_and_materials(parts, name):
    m = parts[name]
    n = EXPECTED_PINS[name]
    assert m.name == name
    assert [p.index for p in m.pins] == list(range(1, n + 1))
    assert set(np.unique(m.face_labels)) == set(range(n + 1))  # every face labelled, each pin has faces
    for k in range(1, n + 1):
        on_pin = m.face_labels == k
        assert np.all(m.face_materials[on_pin] == METAL)
        assert len(np.unique(m.face_groups[on_pin])) == 1
        assert not np.isin(m.face_groups[on_pin][0], m.face_groups[~on_pin])  # its own solid
    assert len(m.faces) < 20_000
    assert_normals_follow_winding(m)


@pytest.mark.parametrize("name", PART_NAMES)
def test_each_pin_is_one_closed_solid_matching_its_truth(parts, name):
    m = parts[name]
    for pin in m.pins:
        assert np.allclose(pin.axis, (0, 0, -1))
        piece = m.submesh(m.face_labels == pin.index)
        assert_closed_outward(piece)
        assert not np.intersect1d(m.faces[m.face_labels == pin.index], m.faces[m.face_labels != pin.index]).size
        v = piece.vertices_mm
        along = (v - pin.base_mm) @ pin.axis
        assert along.min() == pytest.approx(0.0, abs=1e-6)  # the solid starts at the base
        assert along.max() == pytest.approx(pin.length_mm, abs=1e-6)  # the tip is its lowest point
        end = v[along > pin.length_mm - 1e-6]
        extent = np.ptp(end[:, :2], axis=0)
        assert extent.max() == pytest.approx(pin.diameter_mm, abs=1e-6)
        assert (end[:, :2].min(axis=0) + end[:, :2].max(axis=0)) / 2 == pytest.approx(pin.tip_mm[:2], abs=1e-6)


def test_body_is_above_the_board_and_leads_below(parts):
    for m in parts.values():
        body = m.vertices_mm[np.unique(m.faces[m.face_labels == BODY])]
        assert body[:, 2].min() >= -1e-9
        for p in m.pins:
            assert p.tip_mm[2] < 0 <= p.base_mm[2]


@pytest.mark.parametrize("name", ["led5mm", "cap_radial"])
def test_round_bodies_are_as_wide_in_x_as_in_y(parts, name):
    """The automatic grasp breaks ties towards obj y, which puts the two leads side by side in view."""
    m = parts[name]
    extent = np.ptp(m.vertices_mm[np.unique(m.faces[m.face_labels == BODY])], axis=0)
    assert extent[0] == pytest.approx(extent[1], abs=1e-9)


def test_led_anode_longer_and_lead_lengths_option():
    m = make_part("led5mm")
    assert m.pin(2).length_mm > m.pin(1).length_mm
    short = make_part("led5mm", lead_lengths_mm=(10.0, 12.0))
    assert [p.length_mm for p in short.pins] == pytest.approx([10.0, 12.0])
    for bad in [(10.0,), (10.0, -1.0), "long", (10.0, float("nan"))]:
        with pytest.raises(UserError):
            make_part("led5mm", lead_lengths_mm=bad)


def test_dsub9_pin_layout():
    m = make_part("dsub9")
    xy = np.array([p.base_mm[:2] for p in m.pins])
    assert np.allclose(np.diff(xy[:5, 0]), 2.77) and np.allclose(xy[:5, 1], 0.0)
    assert np.allclose(xy[5:, 0], xy[:4, 0] + 1.385) and np.allclose(xy[5:, 1], -2.84)
    assert all(p.diameter_mm == 1.0 for p in m.pins)
    size = np.ptp(m.vertices_mm, axis=0)
    assert size[:2] == pytest.approx((30.8, 12.5), abs=0.01)  # the flange


# --- bending ----------------------------------------------------------------


@pytest.mark.parametrize("name", ["led5mm", "dsub9", "dip8", "to220"])
def test_bend_moves_the_tip_as_commanded(parts, name):
    part = parts[name]
    rng = np.random.default_rng(7)
    chosen = rng.choice([p.index for p in part.pins], size=min(3, part.pin_count), replace=False)
    bends = [PinBend(int(i), float(rng.uniform(0, 89)), float(rng.uniform(-360, 720))) for i in chosen]
    bent = bend_pins(part, bends)
    assert bent.nominal is part and bent.nominal_pins == part.pins
    body = np.unique(part.faces[part.face_labels == BODY])
    assert np.array_equal(bent.mesh.vertices_mm[body], part.vertices_mm[body])
    for b, truth in zip(bends, bent.bends):
        pin0, pin1 = part.pin(b.pin_index), bent.mesh.pin(b.pin_index)
        theta, phi = np.radians(b.angle_deg), np.radians(b.direction_deg)
        d = np.array([np.cos(phi), np.sin(phi), 0.0])  # straight pins: 0 deg = +x, 90 deg = +y
        assert np.allclose(bend_direction(pin0.axis, phi), d)
        r_tip = pin0.base_mm + pin0.length_mm * (np.cos(theta) * pin0.axis + np.sin(theta) * d)
        assert np.allclose(pin1.tip_mm, r_tip, atol=1e-6)
        assert np.allclose(pin1.base_mm, pin0.base_mm)
        assert np.allclose(truth.tip_displacement_mm, r_tip - pin0.tip_mm, atol=1e-6)
        assert truth.tip_deviation_mm == pytest.approx(pin0.length_mm * np.sin(theta), abs=1e-6)
        lateral = np.asarray(truth.tip_displacement_mm)[:2]
        if b.angle_deg > 1:
            assert np.allclose(lateral / np.linalg.norm(lateral), d[:2], atol=1e-9)
        # the whole lead moved rigidly: its faces' vertices, its new tip the lowest point along the new axis
        on_pin = np.unique(part.faces[part.face_labels == b.pin_index])
        rot = np.cross(pin0.axis, d)
        rot /= np.linalg.norm(rot)
        v0 = part.vertices_mm[on_pin] - pin0.base_mm
        c, s = np.cos(theta), np.sin(theta)
        rodrigues = v0 * c + np.cross(rot, v0) * s + np.outer(v0 @ rot, rot) * (1 - c)
        assert np.allclose(bent.mesh.vertices_mm[on_pin], pin0.base_mm + rodrigues, atol=1e-9)
        along = (bent.mesh.vertices_mm[on_pin] - pin1.base_mm) @ pin1.axis
        assert along.max() == pytest.approx(pin1.length_mm, abs=1e-6)
    json.dumps([dataclasses.asdict(t) for t in bent.bends])  # the truth goes into frame files as is
    untouched = [p.index for p in part.pins if p.index not in chosen]
    for i in untouched:
        assert np.array_equal(bent.mesh.pin(i).tip_mm, part.pin(i).tip_mm)
    assert_normals_follow_winding(bent.mesh)  # normals turned with the lead
    assert_closed_outward(bent.mesh.submesh(bent.mesh.face_labels == int(chosen[0])))


def test_bend_direction_reference_falls_back_for_an_x_axis():
    d = bend_direction((1.0, 0.0, 0.0), 0.0)
    assert np.allclose(d, (0, 1, 0))
    assert np.allclose(bend_direction((1.0, 0.0, 0.0), np.pi / 2), np.cross(d, (1, 0, 0)))


@pytest.mark.parametrize(
    "bend",
    [
        PinBend(3, 10.0, 0.0),  # the LED has pins 1 and 2
        PinBend(0, 10.0, 0.0),
        PinBend(1, 90.0, 0.0),
        PinBend(1, -1.0, 0.0),
        PinBend(1, float("nan"), 0.0),
        PinBend(1, 10.0, float("inf")),
    ],
)
def test_bend_refuses_bad_commands(parts, bend):
    with pytest.raises(UserError):
        bend_pins(parts["led5mm"], [bend])


def test_bend_refuses_a_pin_bent_twice(parts):
    with pytest.raises(UserError, match="twice"):
        bend_pins(parts["led5mm"], [PinBend(1, 10.0, 0.0), PinBend(1, 5.0, 90.0)])


def test_zero_bend_changes_nothing(parts):
    part = parts["header_2x5"]
    bent = bend_pins(part, [PinBend(4, 0.0, 123.0)])
    assert np.allclose(bent.mesh.vertices_mm, part.vertices_mm)
    assert bent.bends[0].tip_deviation_mm == 0.0


# --- registry ---------------------------------------------------------------


def test_unknown_part_lists_the_known_names():
    with pytest.raises(UserError) as e:
        make_part("led3mm")
    assert "unknown part 'led3mm'" in str(e.value)
    assert all(name in str(e.value) for name in PART_NAMES)


@pytest.mark.parametrize("name", ["header_3x2", "header_1x41", "header_1x0", "header_1x04", "header"])
def test_bad_header_names_are_user_errors(name):
    with pytest.raises(UserError):
        make_part(name)


def test_header_is_parametric():
    assert make_part("header_1x7").pin_count == 7
    h = make_part("header", rows=2, cols=3)
    assert (h.name, h.pin_count) == ("header_2x3", 6)
    assert make_part("header_2x40").pin_count == 80
    with pytest.raises(UserError):
        make_part("header", rows=3, cols=3)
    with pytest.raises(UserError, match="no option rows"):
        make_part("header_2x5", rows=1)


def test_unknown_option_is_a_user_error():
    with pytest.raises(UserError, match="no option"):
        make_part("dsub9", pins=15)


def test_describe_parts_lists_every_part():
    rows = describe_parts()
    assert [r["name"] for r in rows] == list(PART_NAMES)
    for r in rows:
        assert r["pins"] == EXPECTED_PINS[r["name"]]
        assert r["triangles"] > 0 and r["family"] and r["description"]


# --- bending on a vendor's merged mesh ---------------------------------------

VENDOR_MODELS = ("Diode_THT.3dshapes/D_DO-15_P15.24mm_Horizontal.step",  # leads share vertices with the body
                 "Capacitor_THT.3dshapes/CP_Axial_L37.0mm_D16.0mm_P43.00mm_Horizontal.step")  # long side triangles


@pytest.fixture(scope="module", params=VENDOR_MODELS)
def vendor_part(request):
    """A KiCad model re-meshed as a vendor would (one merged skin), labelled as ``simulate --bundle`` labels a
    CAD file: the segmented pins, and the faces whose centre lies in a pin's cylinder."""
    from setup_tools.segmentation.dataset import KICAD_ROOT
    from setup_tools.segmentation.instances import segment_part
    from setup_tools.segmentation.pins_file import pin_face_labels
    from setup_tools.segmentation.vendor import vendor_model

    if not KICAD_ROOT.is_dir():
        pytest.skip("kicad-packages3d not installed (make kicad-models)")
    part = vendor_model(KICAD_ROOT / request.param).part
    pins = segment_part(part).pins
    assert len(pins) == 2
    labels = pin_face_labels(part, pins)
    return dataclasses.replace(part, face_labels=labels, face_materials=np.where(labels > 0, METAL, PLASTIC), pins=pins)


def surface_mm2(mesh) -> float:
    tri = mesh.vertices_mm[mesh.faces]
    return float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum() / 2)


def test_a_lead_of_a_merged_mesh_is_cut_free_at_its_base(vendor_part):
    part = vendor_part
    pin = part.pin(2)
    tied = np.intersect1d(np.unique(part.faces[part.face_labels == 2]), np.unique(part.faces[part.face_labels != 2]))
    free = free_leads(part, [2])
    mine = free.face_labels == 2
    assert not np.intersect1d(np.unique(free.faces[mine]), np.unique(free.faces[~mine])).size
    assert tied.size or mine.sum() > (part.face_labels == 2).sum()  # it was tied: shared corners or sides labelled body
    assert surface_mm2(free) == pytest.approx(surface_mm2(part), rel=1e-9)  # the same surface, only cut
    corners = free.vertices_mm[free.faces[mine]].reshape(-1, 3)
    assert ((corners - pin.base_mm) @ pin.axis).min() > -1e-6  # nothing of the body above the base turns with it
    assert ((corners - pin.base_mm) @ pin.axis).max() == pytest.approx(pin.length_mm, abs=0.05)  # the lead's whole length, base to tip
    body = free.vertices_mm[np.unique(free.faces[free.face_labels == BODY])]
    near = pin.holds(body, margin_mm=0.0) & ((body - pin.base_mm) @ pin.axis > 0.05)
    assert not near.any()  # no body face left on the lead below its base


def test_a_lead_of_a_merged_mesh_bends_rigidly(vendor_part):
    part = vendor_part
    pin0 = part.pin(2)
    bend = PinBend(2, 12.0, 30.0)
    bent = bend_pins(part, [bend])  # before: "pin 2 shares vertices with other faces; it cannot bend rigidly"
    free = free_leads(part, [2])
    assert bent.nominal is part and np.array_equal(bent.mesh.faces, free.faces)
    theta, phi = np.radians(bend.angle_deg), np.radians(bend.direction_deg)
    d = bend_direction(pin0.axis, phi)
    assert np.allclose(bent.mesh.pin(2).tip_mm, pin0.base_mm + pin0.length_mm * (np.cos(theta) * pin0.axis + np.sin(theta) * d))
    mine = np.unique(free.faces[free.face_labels == 2])
    still = np.setdiff1d(np.arange(len(free.vertices_mm)), mine)
    assert np.array_equal(bent.mesh.vertices_mm[still], free.vertices_mm[still])
    rel0, rel1 = free.vertices_mm[mine] - pin0.base_mm, bent.mesh.vertices_mm[mine] - pin0.base_mm
    assert np.allclose(np.linalg.norm(rel1, axis=1), np.linalg.norm(rel0, axis=1), atol=1e-9)
    assert np.allclose(rel1 @ bent.mesh.pin(2).axis, rel0 @ pin0.axis, atol=1e-9)  # turned with its axis
