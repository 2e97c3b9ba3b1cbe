"""The part's own frame (part_frame): moved copies of real KiCad models give the same frame and the same
pins; where the geometry cannot decide, one line says what to give."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.errors import UserError
from setup_tools.cad.loading import read_cad
from setup_tools.cad.mesh import BODY, PLASTIC
from setup_tools.parts import make_part
from setup_tools.parts.primitives import box
from setup_tools.segmentation.dataset import KICAD_ROOT
from setup_tools.segmentation.evaluate import random_placement
from setup_tools.segmentation.instances import segment_part
from setup_tools.segmentation.part_frame import parse_axis, part_frame

needs_kicad = pytest.mark.skipif(not KICAD_ROOT.is_dir(), reason="kicad-packages3d not installed (make kicad-models)")
MODELS = ["Connector_PinHeader_2.54mm.3dshapes/PinHeader_2x03_P2.54mm_Vertical.step",
          "LED_THT.3dshapes/LED_D5.0mm.step",
          "Connector_Dsub.3dshapes/DSUB-9_Male_Horizontal_P2.77x2.84mm_EdgePinOffset4.94mm_Housed_MountingHolesOffset7.48mm.step"]


@pytest.fixture(scope="module")
def kicad_parts():
    if not KICAD_ROOT.is_dir():
        pytest.skip("kicad-packages3d not installed")
    return {m: read_cad(KICAD_ROOT / m).part for m in MODELS}


@needs_kicad
@pytest.mark.parametrize("model", MODELS)
def test_moved_copies_of_kicad_models_have_the_same_frame(kicad_parts, model):
    part = kicad_parts[model]
    frame = part_frame(part)
    assert frame.axis @ [0.0, 0.0, -1.0] > np.cos(np.radians(0.5))  # KiCad draws the leads along -z
    rng = np.random.default_rng(7)
    size = float(np.max(np.ptp(part.vertices_mm, axis=0)))
    for _ in range(3):
        a_T_obj = random_placement(rng, size)
        moved = part_frame(part.transformed(a_T_obj))
        # the canonical frame sees the moved copy exactly as the original: net_T_a @ a_T_obj == net_T_obj
        np.testing.assert_allclose(moved.net_T_obj @ a_T_obj, frame.net_T_obj, atol=1e-6)


@needs_kicad
def test_moved_copies_of_a_kicad_model_give_the_same_pins(kicad_parts):
    part = kicad_parts[MODELS[0]]
    seg = segment_part(part)
    assert len(seg.pins) == 6
    assert {round(p.diameter_mm, 3) for p in seg.pins} == {0.64}  # KiCad's square 0.64 mm tails, one width
    assert all(p.axis[2] < -0.9999 for p in seg.pins)
    a_T_obj = random_placement(np.random.default_rng(3), 10.0)
    moved = segment_part(part.transformed(a_T_obj))
    assert len(moved.pins) == 6
    tips = np.array([p.tip_mm for p in seg.pins]) @ a_T_obj[:3, :3].T + a_T_obj[:3, 3]
    for pin in moved.pins:
        assert np.min(np.linalg.norm(tips - pin.tip_mm, axis=1)) < 0.01
        assert pin.diameter_mm == pytest.approx(0.64, abs=1e-3)


def test_a_header_turned_onto_its_side_and_centred_keeps_its_pins():
    """The issue's vendor cases: turned 90 deg about x and centred on its bounding box, a 1x4 header still
    gives its 4 tails (not its posts, nor nothing)."""
    part = make_part("header_1x4")
    a_T_obj = np.eye(4)
    a_T_obj[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    moved = part.transformed(a_T_obj)
    moved = moved.transformed(np.r_[np.c_[np.eye(3), -moved.vertices_mm.mean(axis=0)], [[0, 0, 0, 1]]])
    from dataclasses import replace

    from setup_tools.cad.mesh import UNLABELLED

    seg = segment_part(replace(moved, face_labels=np.full(len(moved.faces), UNLABELLED), pins=()))
    assert len(seg.pins) == 4
    truth = np.array([p.tip_mm for p in moved.pins])
    assert all(np.min(np.linalg.norm(truth - p.tip_mm, axis=1)) < 0.3 for p in seg.pins)


def test_no_leads_and_bad_axes_say_what_to_give():
    box_part = box((-5.0, -3.0, 0.0), (5.0, 3.0, 4.0), material=PLASTIC, label=BODY)
    assert part_frame(box_part).source == "file"  # nothing to go by: the file's own frame
    with pytest.raises(UserError, match="--seating-z"):
        part_frame(box_part, insertion_axis=np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(parse_axis("-z"), [0, 0, -1])
    np.testing.assert_allclose(parse_axis("x"), [1, 0, 0])
    np.testing.assert_allclose(parse_axis("0,3,-4"), [0, 0.6, -0.8])
    for bad in ("down", "0,0", "0,0,0"):
        with pytest.raises(UserError, match="--insertion-axis"):
            parse_axis(bad)


def test_a_given_axis_and_seating_plane_are_used():
    part = make_part("led5mm")
    frame = part_frame(part, insertion_axis=np.array([0.0, 0.0, -1.0]), seating_mm=1.5)
    assert frame.source == "given"
    np.testing.assert_allclose(frame.net_T_obj[2], [0.0, 0.0, 1.0, -1.5], atol=1e-12)  # z up, seating at z = 0


SMD = "Connector_PinHeader_2.00mm.3dshapes/PinHeader_1x04_P2.00mm_Vertical_SMD_Pin1Left.step"
SMD_CASES = [SMD, "Connector_PinHeader_2.54mm.3dshapes/PinHeader_2x03_P2.54mm_Vertical_SMD.step",
             "Connector_PinSocket_2.54mm.3dshapes/PinSocket_1x10_P2.54mm_Vertical_SMD_Pin1Left.step"]


@needs_kicad
@pytest.mark.parametrize("model", SMD_CASES)
def test_smd_parts_are_refused_in_any_placement(model):
    """An SMD header's mating posts are its only lead end (and an SMD socket's pads seen from the side): in
    every placement, and as a vendor's merged mesh, no pins and the refusal says why."""
    from setup_tools.segmentation.vendor import vendor_model

    part = read_cad(KICAD_ROOT / model).part
    size = float(np.max(np.ptp(part.vertices_mm, axis=0)))
    rng = np.random.default_rng(11)
    for moved in [part, vendor_model(KICAD_ROOT / model).part] + [part.transformed(random_placement(rng, size))
                                                                 for _ in range(3)]:
        seg = segment_part(moved)
        assert not seg.pins and np.all(seg.part.face_labels == BODY)
        assert "no through-hole leads" in seg.refusal() and "--pins" in seg.refusal()


@needs_kicad
def test_an_smd_socket_no_end_of_which_shows_a_lead_gets_no_pins_in_any_placement():
    """No end of this SMD DIP socket shows a lead, so the network runs in the file's own frame; turned out
    of KiCad's frame its contacts were taken for 1-11 pins (5 of 10 placements): now pins count only where
    they stick out below the body, so every placement gets none and the refusal that says what to give."""
    part = read_cad(KICAD_ROOT / "Package_DIP.3dshapes/DIP-10_W8.89mm_SMDSocket.step").part
    size = float(np.max(np.ptp(part.vertices_mm, axis=0)))
    rng = np.random.default_rng(0)
    for moved in [part] + [part.transformed(random_placement(rng, size)) for _ in range(5)]:
        seg = segment_part(moved)
        assert not seg.pins and np.all(seg.part.face_labels == BODY)
        assert "--insertion-axis" in seg.refusal() and "--pins" in seg.refusal()


@needs_kicad
def test_the_through_hole_twin_of_an_smd_header_is_not_refused():
    part = read_cad(KICAD_ROOT / SMD.replace("_SMD_Pin1Left", "")).part
    for moved in (part, part.transformed(random_placement(np.random.default_rng(5), 10.0))):
        seg = segment_part(moved)
        assert len(seg.pins) == 4 and seg.refusal() is None


@needs_kicad
def test_building_an_smd_part_is_a_one_line_refusal(tmp_path, capsys):
    from setup_tools.cli import main

    assert main(["build", str(KICAD_ROOT / SMD), "-o", str(tmp_path / "smd.pinb")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no through-hole leads" in err and "posts and pads" in err
    assert not list(tmp_path.iterdir())



@needs_kicad
def test_a_kicad_part_whose_leads_the_geometry_misses_keeps_its_pins():
    """No end of this crystal shows a lead to the cross-sections, so the network runs in the file's own frame
    (KiCad's): its 2 pins stand, not refused as an SMD part's."""
    seg = segment_part(read_cad(KICAD_ROOT / "Crystal.3dshapes/Crystal_DS10_D1.0mm_L4.3mm_Vertical.step").part)
    assert len(seg.pins) == 2 and seg.refusal() is None
