"""The set-up pipeline: inspection-pose selection by pin visibility, and the bundle it writes.

Visibility is checked against an independent measure: each pin rendered alone gives its silhouette
pixels, and the scene without that pin must leave them background (nothing in front, nothing behind).
"""

import hashlib
import io
import shutil
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from bundle_support import make_bundle

from service.bundle.archive import BundleError, generate_key_pair, read_bundle, write_bundle
from service.bundle.contract import MAX_TEMPLATE_POINTS, SYMBOL_LIMITS
from service.core import transforms as T
from service.core.config_schema import validate
from service.core.errors import UserError
from setup_tools.build.bundle_builder import (
    _next_version,
    _within_the_device_caps,
    build_bundle,
    load_signing_key,
    separate_pins,
    write_key_pair,
)
from setup_tools.build.pose_selection import FULLY_VISIBLE, MEASURED_FROM, MOSTLY_SEEN, SLIP_VISIBLE, select_pose, slip_corners
from setup_tools.cad.mesh import BODY, METAL, PartMesh, Pin
from setup_tools.cell.description import CELL_SCHEMA, cell_from_dict, default_cell
from setup_tools.cell.grasp import Grasp, default_grasp, finger_mesh
from setup_tools.parts import make_part
from setup_tools.sim.render import Renderer, RenderItem
from setup_tools.sim.scene import InHandState

CELL = default_cell()
# turns on and between the selection's 5-degree grid, as in-hand states (dx mm, dy mm, dtheta deg)
CHECK_TURNS = tuple((0.0, 0.0, a) for a in (-20.0, -7.5, 2.5, 12.5, 20.0))


def _cell(*views) -> object:
    """A default cell whose candidate poses are ``(name, azimuth_deg, elevation_deg)``."""
    poses = [{"name": n, "view": {"azimuth_deg": az, "elevation_deg": el}} for n, az, el in views]
    return cell_from_dict(validate(CELL_SCHEMA, {"inspection_poses": poses}, source="test"), source="test")


def test_a_pose_that_loses_the_part_is_reported_not_chosen():
    cell = cell_from_dict(validate(CELL_SCHEMA, {"inspection_poses": [
        {"name": "aside", "cam_T_g": [[1, 0, 0, 200], [0, 1, 0, 0], [0, 0, 1, 150], [0, 0, 0, 1]]},
        {"name": "front", "view": {}}]}, source="test"), source="test")
    part = make_part("header_1x4")
    sel = select_pose(part, cell, default_grasp(part, cell.gripper))
    aside = sel.candidates[0]
    assert aside.status == "out_of_image" and "leaves the 1920x1080 image in pose 'aside'" in aside.reason
    assert sel.chosen == "front" and "out of image" in sel.table() and sel.to_dict()["candidates"][0]["score"] == -1


def _mask_visibility(part, cell, grasp, pose_name, states) -> dict:
    """Per pin, the worst share over ``states`` (dx mm, dy mm, dtheta deg) of its silhouette pixels (from
    MEASURED_FROM of its length to the tip) where the scene without the pin shows background."""
    pose = cell.pose(pose_name)
    fingers = finger_mesh(cell.gripper, grasp.gap_mm)
    K = cell.camera.K
    meshes = {p.index: (part.submesh(part.face_labels == p.index), part.submesh(part.face_labels != p.index)) for p in part.pins}
    worst = {}
    with Renderer(cell.camera, samples=0, jitter=1) as r:
        for state in states:
            cam_T_obj = pose.cam_T_g @ InHandState(*state).g_T_obj(grasp)
            for pin in part.pins:
                alone, rest = meshes[pin.index]
                a = r.render([RenderItem(alone, cam_T_obj)])
                v, u = np.nonzero(a.face_id >= 0)
                z = a.depth_mm[v, u].astype(np.float64)
                x_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
                along = (T.apply(T.invert(cam_T_obj), x_cam) - pin.base_mm) @ pin.axis
                span = along >= MEASURED_FROM * pin.length_mm
                assert span.sum() > 20, (pin.index, state)
                others = r.render([RenderItem(rest, cam_T_obj), RenderItem(fingers, pose.cam_T_g)])
                share = float(np.mean(others.face_id[v[span], u[span]] < 0))
                worst[pin.index] = min(worst.get(pin.index, 1.0), share)
    return worst


@pytest.mark.parametrize("name", ["led5mm", "header_1x4", "dsub9"])
def test_chosen_pose_shows_every_pin_over_the_in_hand_range(name):
    part = make_part(name)
    grasp = default_grasp(part, CELL.gripper)
    sel = select_pose(part, CELL, grasp)
    assert sel.problem() is None and sel.chosen_candidate.status == "ok", sel.table()
    worst = _mask_visibility(part, CELL, grasp, sel.chosen, CHECK_TURNS)
    assert min(worst.values()) >= FULLY_VISIBLE, (sel.chosen, worst)
    slipped = _mask_visibility(part, CELL, grasp, sel.chosen, slip_corners(CELL.in_hand_range))
    assert min(slipped.values()) >= SLIP_VISIBLE, (sel.chosen, slipped)


def test_a_finger_covering_leads_of_a_slid_part_is_known_at_set_up():
    """header_1x4 seen from 20 deg below: slid towards the palm (+dy), the middle leads pass in front of
    the far finger; straight on (front) they stay clear of the fingers."""
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    below = select_pose(part, CELL, grasp, pose_name="below20").chosen_candidate
    assert below.status == "occluded"
    middle = {p.index: p for p in below.pins if p.index in (2, 3)}
    for p in middle.values():
        assert p.visible < SLIP_VISIBLE and p.state == p.slip_state and p.state[1] > 0, p  # slid towards the palm
        assert p.state[0] != 0 and abs(p.state[2]) == CELL.in_hand_range.dtheta_deg  # a corner of the range
        assert p.causes["in_front_of_fingers"] + p.causes["occluded_fingers"] > 1 - SLIP_VISIBLE, p.causes
    for p in middle.values():  # the independent measure agrees, at the reported state and at dy +1.9 mm, no turn
        assert _mask_visibility(part, CELL, grasp, "below20", [p.state])[p.index] < SLIP_VISIBLE
    assert max(_mask_visibility(part, CELL, grasp, "below20", [(0.0, 1.9, 0.0)])[k] for k in middle) < FULLY_VISIBLE
    assert all(_mask_visibility(part, CELL, grasp, "below20", [(0.0, 0.0, 0.0)])[k] >= FULLY_VISIBLE for k in middle)
    front = select_pose(part, CELL, grasp, pose_name="front").chosen_candidate
    assert front.status == "ok" and min(p.slip_visible for p in front.pins) >= SLIP_VISIBLE
    assert "in_front_of_fingers" in below.to_dict()["pins"][0] and below.to_dict()["worst_at"]["dy_mm"] > 0


def test_two_row_header_needs_more_than_a_turned_view():
    """header_2x5: straight on the back row hides behind the front row; turned 25 deg about the pins
    the rows stand apart at the nominal grasp, but slid to a corner of the range the end leads go
    behind a finger (checked against the independent measure)."""
    cell = _cell(("front", 0, 0), ("above20", 0, 20), ("left25", -25, 0))
    part = make_part("header_2x5")
    grasp = default_grasp(part, cell.gripper)
    sel = select_pose(part, cell, grasp)
    assert sel.chosen == "left25", sel.table()
    by_name = {c.name: c for c in sel.candidates}
    assert by_name["front"].status == "occluded" and by_name["front"].score < 0.5
    assert min(_mask_visibility(part, cell, grasp, "front", [(0.0, 0.0, 0.0)]).values()) < 0.5
    assert min(_mask_visibility(part, cell, grasp, "left25", CHECK_TURNS).values()) >= FULLY_VISIBLE
    w = by_name["left25"].worst
    assert w.visible < SLIP_VISIBLE and w.state in slip_corners(cell.in_hand_range)
    assert _mask_visibility(part, cell, grasp, "left25", [w.state])[w.index] < SLIP_VISIBLE


@pytest.fixture(scope="module")
def rows_along_sight():
    """header_2x5 in a cell whose poses all look along its pin rows (no turn about the pin axis)."""
    cell = _cell(("front", 0, 0), ("above20", 0, 20), ("below20", 0, -20))
    part = make_part("header_2x5")
    return part, cell, default_grasp(part, cell.gripper)


def test_every_pose_occluding_a_pin_is_reported_and_refused(rows_along_sight, tmp_path):
    part, cell, grasp = rows_along_sight
    sel = select_pose(part, cell, grasp)
    assert all(c.status == "occluded" for c in sel.candidates), sel.table()
    assert sel.problem().startswith("every candidate pose occludes a pin; best: pose ")
    for allow in (False, True):  # with allow_occluded too: pin 3 is seen in some in-hand states, so most parts would reject
        with pytest.raises(UserError, match="every candidate pose occludes a pin"):
            build_bundle(part, cell, grasp, tmp_path / "h.pinb", allow_occluded=allow)
    assert not (tmp_path / "h.pinb").exists()
    assert (tmp_path / "h.poses.png").stat().st_size > 0  # the sheet shows why
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.poses.png"]  # no temp files left


def test_pins_hidden_only_beyond_the_cells_range_are_inspected(tmp_path):
    """header_2x5, default cell: the paper's +-20 deg turns and the slip corners bring the rows within a pin
    width, the cell's in-hand range mostly does not: every pin is inspected, no flag needed."""
    part = make_part("header_2x5")
    grasp = default_grasp(part, CELL.gripper)
    report = build_bundle(part, CELL, grasp, tmp_path / "h.pinb")
    pins = read_bundle(report.bundle).manifest["pins"]
    assert all(p["inspect"] for p in pins) and report.uninspected_pins == [] == report.selection.occluded_pins()
    c = report.selection.chosen_candidate
    assert c.status == "occluded" and min(p.visible for p in c.pins) < SLIP_VISIBLE, report.selection.table()
    assert all(p.seen >= MOSTLY_SEEN for p in c.pins)
    assert not report.poor_pins  # the view-aware bar model measures the turned rows' pins well enough


@pytest.fixture(scope="module")
def header(tmp_path_factory):
    """header_1x4 built twice to the same file (the second signed), the first bundle kept in memory."""
    root = tmp_path_factory.mktemp("build")
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    private, public = generate_key_pair()
    first = build_bundle(part, CELL, grasp, root / "h.pinb", hole_diameter_mm=1.2)
    b1 = read_bundle(first.bundle)
    second = build_bundle(part, CELL, grasp, root / "h.pinb", hole_diameter_mm=1.2, signing_key=private)
    return {"root": root, "part": part, "grasp": grasp, "first": first, "b1": b1, "second": second, "public": public}


def test_build_report_and_bundle_contents(header):
    r = header["first"]
    assert r.pose == "front" and r.selection.chosen == "front" and len(r.selection.candidates) == len(CELL.inspection_poses)
    assert set(r.stages_s) >= {"pose_selection", "templates", "finger_mask", "pin_models", "bundle_write", "total"}
    assert r.stages_s["total"] >= sum(v for k, v in r.stages_s.items() if k != "total") - 1e-6
    assert r.sheet.is_file() and r.sheet.name == "h.poses.png"
    b = header["b1"]
    assert b.preview_png.startswith(b"\x89PNG")
    sel = b.manifest["inspection_pose"]["selection"]
    assert [c["name"] for c in sel["candidates"]] == [p.name for p in CELL.inspection_poses] and not sel["forced"]
    assert all(p["inspect"] and p["visibility"] >= FULLY_VISIBLE for p in b.manifest["pins"])
    # the guard band the selection predicted is the bundle's; only the winner needed predicting
    table = r.to_dict()["pose_selection"]["candidates"]
    assert table[0]["guard_band_mm"] == round(b.manifest["inspection"]["guard_band_mm"], 4) < 0.1
    assert all(c["guard_band_mm"] is None for c in table[1:]) and r.poor_pins == []


def _same(a, b) -> bool:
    """Identical arrays: dtype, shape and every byte (NaN included)."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_version_increments_and_rebuild_gives_identical_arrays(header):
    b1 = header["b1"]
    b2 = read_bundle(header["second"].bundle, trusted_keys=(header["public"],))
    assert (b1.version, b2.version) == (1, 2) and b2.signed_by == header["public"].hex()
    assert sorted(b1.arrays) == sorted(b2.arrays)
    for k in b1.arrays:
        assert _same(b1.arrays[k], b2.arrays[k]), k
    assert b1.preview_png == b2.preview_png
    other = header["root"] / "other.pinb"
    shutil.copy(header["second"].bundle, other)  # v2 of the same part: --version overrides the increment
    forced = build_bundle(header["part"], CELL, header["grasp"], other, hole_diameter_mm=1.2, version=7, pose_name="front")
    assert forced.version == read_bundle(other).version == 7
    assert forced.selection.forced and [c.name for c in forced.selection.candidates] == ["front"]
    warnings = []
    assert _next_version(other, "hdr4", warnings) == 1 and "a bundle of part 'header_1x4' version 7" in warnings[0]
    (header["root"] / "junk.pinb").write_bytes(b"not a zip")
    assert _next_version(header["root"] / "junk.pinb", "hdr4", warnings) == 1 and "not a readable bundle" in warnings[1]


def test_round_trip_keeps_every_array(header, tmp_path):
    b = header["b1"]
    again = read_bundle(write_bundle(tmp_path / "copy.pinb", b.manifest, b.arrays, preview_png=b.preview_png))
    assert again.manifest == b.manifest and again.preview_png == b.preview_png
    for k, a in b.arrays.items():
        assert _same(again.arrays[k], a), k


def _changed_member(src, dst, member):
    """Copy a bundle with one byte of ``member`` changed (the checksum list kept as it was)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = bytearray(zin.read(info))
            if info.filename == member:
                data[len(data) // 2] ^= 0x01
            zout.writestr(info, bytes(data))
    return dst


@pytest.mark.parametrize("member", ["arrays/tmpl_points_obj.npy", "manifest.yaml", "preview.png"])
def test_one_changed_byte_fails_verification(header, tmp_path, member):
    src = header["second"].bundle
    with pytest.raises(BundleError, match="checksum mismatch"):
        read_bundle(_changed_member(src, tmp_path / "x.pinb", member))


def test_one_changed_byte_in_the_file_fails_verification(header, tmp_path):
    data = bytearray(header["second"].bundle.read_bytes())
    data[len(data) // 3] ^= 0x01
    (tmp_path / "x.pinb").write_bytes(bytes(data))
    with pytest.raises(BundleError):
        read_bundle(tmp_path / "x.pinb")


def test_resigned_sums_fail_the_signature(header, tmp_path):
    """Changing a member and its checksum line is caught by the signature."""
    src = header["second"].bundle
    with zipfile.ZipFile(src) as z:
        members = {i.filename: z.read(i) for i in z.infolist()}
    manifest = yaml.safe_load(members["manifest.yaml"])
    pin = manifest["pins"][0]  # a limit widened with its hole, so that only the signature tells
    pin["hole_diameter_mm"], pin["allowed_deviation_mm"] = pin["diameter_mm"] + 10.0, 5.0
    members["manifest.yaml"] = yaml.safe_dump(manifest, sort_keys=False).encode()

    members["SHA256SUMS"] = "".join(f"{hashlib.sha256(d).hexdigest()}  {n}\n" for n, d in members.items()
                                    if n not in ("SHA256SUMS", "SHA256SUMS.sig")).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for n, d in members.items():
            z.writestr(n, d)
    (tmp_path / "x.pinb").write_bytes(buf.getvalue())
    read_bundle(tmp_path / "x.pinb")  # checksums alone agree
    with pytest.raises(BundleError, match="signature does not verify"):
        read_bundle(tmp_path / "x.pinb", trusted_keys=(header["public"],))


def _pinless(name="block"):
    box = make_part("header_1x4")
    body = box.submesh(box.face_labels == BODY)
    return PartMesh(name, body.vertices_mm, body.faces, body.face_labels, body.face_materials, body.vertex_normals)


@pytest.mark.parametrize("case, match", [
    ("no pins", "no pins found"),
    ("hole smaller than pin", "pin 1: hole diameter 0.500 mm is not larger than the pin"),
    ("outside the image", "part leaves the image in every candidate pose"),
    ("forced pose outside the image", "part leaves the 1920x1080 image in pose 'left30'"),
])
def test_bad_input_is_a_one_line_error_and_no_bundle(case, match, tmp_path):
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    kwargs = {}
    if case == "no pins":
        part = _pinless()
    elif case == "hole smaller than pin":
        kwargs["hole_diameter_mm"] = 0.5
    else:
        far = grasp.g_T_obj.copy()
        far[1, 3] += 100.0  # up along the fingers: above every candidate's field of view
        grasp = Grasp(far, grasp.gap_mm, source="far.yaml")
        if case.startswith("forced"):
            kwargs["pose_name"] = "left30"
    with pytest.raises(UserError, match=match) as e:
        build_bundle(part, CELL, grasp, tmp_path / "x.pinb", **kwargs)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "x.pinb").exists() and not list(tmp_path.glob(".*tmp"))


def test_key_files(tmp_path):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    private, public, hex_public = write_key_pair(tmp_path / "k")
    assert (private.stat().st_mode & 0o077) == 0 and public.read_text().strip() == hex_public
    with pytest.raises(UserError, match="never overwritten"):
        write_key_pair(tmp_path / "k")
    key = load_signing_key(private)
    signed = make_bundle(tmp_path / "s.pinb", signing_key=key)
    assert read_bundle(signed, trusted_keys=(bytes.fromhex(hex_public),)).signed_by == hex_public
    pem = Ed25519PrivateKey.generate().private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                     serialization.NoEncryption())
    (tmp_path / "k.pem").write_bytes(pem)
    assert len(load_signing_key(tmp_path / "k.pem")) == 32
    (tmp_path / "bad").write_text("not a key\n")
    with pytest.raises(UserError, match="bad: expected an ed25519 private key"):
        load_signing_key(tmp_path / "bad")


def test_separate_pins_gives_each_pin_its_own_vertices():
    """A segmented CAD mesh is one surface: the pin faces share vertices with the body's."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, -3]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4]])
    pin = Pin(1, np.array([0.5, 0.5, 0.0]), np.array([0.5, 0.5, -3.0]), 0.5)
    part = PartMesh("t", v, f, [BODY, BODY, 1, 1], [0, 0, METAL, METAL], pins=(pin,))
    out = separate_pins(part)
    body, mine = np.unique(out.faces[out.face_labels == BODY]), np.unique(out.faces[out.face_labels == 1])
    assert not np.intersect1d(body, mine).size
    np.testing.assert_array_equal(out.vertices_mm[out.faces], part.vertices_mm[part.faces])
    assert separate_pins(out) is out


def test_a_view_over_the_device_caps_is_one_line_before_anything_is_written():
    """A vendor's finely tessellated terminal block gave 182,168 model points: a traceback from the archive writer
    after the whole build; the build now names the figure and the cap."""
    def view(points, per_template):
        offsets = np.arange(0, points + 1, per_template)
        return SimpleNamespace(pose=SimpleNamespace(name="front"),
                               arrays={"tmpl_points_obj": np.zeros((points, 3)), "tmpl_offsets": offsets})

    _within_the_device_caps("block", view(SYMBOL_LIMITS["N"], MAX_TEMPLATE_POINTS))  # at the caps: fine
    with pytest.raises(UserError, match=r"block: view front: 65,537 model points, more than the 65,536"):
        _within_the_device_caps("block", view(SYMBOL_LIMITS["N"] + 1, 1))
    with pytest.raises(UserError, match=r"model points in one template, more than the 8,192"):
        _within_the_device_caps("block", view(2 * (MAX_TEMPLATE_POINTS + 1), MAX_TEMPLATE_POINTS + 1))


def test_templates_of_a_detailed_outline_are_thinned_to_what_the_device_runs(monkeypatch):
    """A vendor 16-way terminal block (173,005 model points) and a DE-25 (141,260) were refused over the device's
    caps; the templates now take their edge points sparser until they fit, over the whole outline."""
    from setup_tools.build import templates
    from setup_tools.cell.description import default_cell
    from setup_tools.cell.grasp import default_grasp
    from setup_tools.parts import make_part

    part, cell = make_part("dsub9"), default_cell()
    pose, grasp = cell.pose("front"), default_grasp(part, cell.gripper)
    angles = np.linspace(-10.0, 10.0, 5)

    def build():
        return templates.build_templates(part, cell.camera, pose.cam_T_g, grasp.g_T_obj, angles, lighting=cell.lighting)

    full = build()
    monkeypatch.setitem(templates.SYMBOL_LIMITS, "N", 5 * 400)
    monkeypatch.setitem(templates.SYMBOL_LIMITS, "M", 5 * 150)
    thin = build()
    assert np.diff(full.offsets).min() > 400 and np.diff(thin.offsets).max() <= 400
    for _, offsets in thin.search_rows.values():
        assert np.diff(offsets).max() <= 150
    # the same outline, only sparser: every thinned point lies on the full template's edges (within its 2 px spacing)
    first = full.points_obj[:full.offsets[1]]
    gap = np.linalg.norm(thin.points_obj[:thin.offsets[1], None] - first[None], axis=2).min(axis=1)
    assert gap.max() < 0.2
    span = lambda p: np.ptp(p, axis=0)  # noqa: E731
    np.testing.assert_allclose(span(thin.points_obj[:thin.offsets[1]]), span(first), atol=0.3)
