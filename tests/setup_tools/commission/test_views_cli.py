"""``pinspect-setup commission`` on a two-view bundle: frames of a look the set-up never rendered (the held-out
shading, every camera turned off its calibrated pose), where the set-up's bundle rejects straight parts as TILTED."""

import json
import shutil

import numpy as np
import pytest
from command_line import assert_user_error, run

from service.bundle.archive import read_bundle
from service.bundle.contract import SCHEMA_VERSION
from service.vision.multi_view import MultiViewInspector
from service.vision.result import ResultCode
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES, across_sight_directions
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.commission.frames import read_frames
from setup_tools.parts import make_part
from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set

CELL = default_cell()
TURN = (3.0, -2.0)  # deg: both real cameras off their calibrated poses
GOOD = 14


def held_out_frames(part, grasp, out, *, frames, seed, views, bends=BendRange()):
    """Every view of each frame as a real two-camera cell gives them (held-out shading, cameras turned, the
    standard disturbances), images only."""
    spec = SimulationSpec(frames=frames, seed=seed, disturbances=STANDARD_DISTURBANCES, shading="heldout",
                          camera_turn_deg=TURN, jitter=1, views=views, bends=bends)
    simulate_set(part, CELL, grasp, spec, out, show_progress=False)
    for f in out.glob("*.json"):
        f.unlink()


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    root = tmp_path_factory.mktemp("commission_views")
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, root / "header.pinb", hole_diameter_mm=1.2, version=1, views=2)
    m = read_bundle(root / "header.pinb").manifest
    views = (m["inspection_pose"]["name"], m["views"][0]["name"])
    held_out_frames(part, grasp, root / "good", frames=GOOD, seed=21, views=views)
    held_out_frames(part, grasp, root / "other", frames=6, seed=22, views=views)  # not learned from
    # three parts with a pin bent well over its limit along the first camera's line of sight: only the second sees it
    along = across_sight_directions(part, CELL, CELL.pose(views[0]), grasp, part.pins[1])[0] + 90.0
    held_out_frames(part, grasp, root / "bent", frames=3, seed=23, views=views,
                    bends=BendRange(fraction=1.0, angle_deg=(14.0, 16.0), direction_deg=along))
    shutil.copytree(root / "good", root / "mixed")
    for f in (root / "bent").glob("*.png"):
        shutil.copy(f, root / "mixed" / f"bent_{f.name}")
    return root


def _codes(bundle_path, folder) -> list:
    mv = MultiViewInspector(read_bundle(bundle_path))
    return [mv.inspect(list(f.images)).code for f in read_frames(folder, views=2, size=(1920, 1080))]


def test_two_view_commissioning_removes_the_tilted_rejects(cell, tmp_path):
    root = cell
    assert _codes(root / "header.pinb", root / "other").count(ResultCode.TILTED) >= 4  # the set-up's bundle in this cell
    out = tmp_path / "header-2.pinb"
    p = run("commission", root / "header.pinb", root / "good", "-o", out, "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert (r["version"], r["frames"], r["frames_used"], r["excluded"]) == (2, GOOD, GOOD, [])
    assert r["before"]["codes"].get("TILTED", 0) >= GOOD // 2 and r["after"]["accepted"] == GOOD
    assert any("views' fixed bias" in c for c in r["changes"]) and any(c.startswith("view 1 (") for c in r["changes"])
    # frames it never saw: no straight part rejected any more
    assert _codes(out, root / "other") == [ResultCode.ACCEPT] * 6
    # the provenance: both views' files, per-view figures, the learned bias of the second view
    b = read_bundle(out)
    c = b.manifest["commissioning"]
    assert b.manifest["schema_version"] == SCHEMA_VERSION and c["frames_used"] == GOOD
    assert len(c["frame_sha256"]) == 2 * GOOD and len(set(c["frame_sha256"])) == 2 * GOOD
    views = c["after"]["views"]
    assert [v["view"] for v in views] == [0, 1] and "fixed_bias" in views[1] and "fixed_bias" not in views[0]
    e = np.asarray(views[1]["fixed_bias"]["cam_T_g_times"])
    before_m = read_bundle(root / "header.pinb").manifest
    assert np.allclose(b.manifest["views"][0]["cam_T_g"], np.asarray(before_m["views"][0]["cam_T_g"]) @ e, atol=1e-4)
    assert c["after"]["tilt_median_deg"] < c["before"]["tilt_median_deg"]
    # what the device reads: the vector guard band leaves every pin its accept margin
    guard = b.manifest["inspection"]["vector_guard_band_mm"]
    assert guard > 0 and all(q["straight_max_mm"] < p["allowed_deviation_mm"] - guard
                             for q, p in zip(c["pins"], b.manifest["pins"]))


def test_a_bend_only_the_second_view_sees_is_left_out_not_learned(cell, tmp_path):
    p = run("commission", cell / "header.pinb", cell / "mixed", "-o", tmp_path / "c.pinb", "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert sorted(e["frame"] for e in r["excluded"]) == ["bent_frame_0000", "bent_frame_0001", "bent_frame_0002"]
    assert all(e["reason"].startswith("view 1 (") and "reads bent" in e["reason"] for e in r["excluded"]), r["excluded"]
    assert r["frames_used"] == GOOD and r["after"]["accepted"] == GOOD


def test_a_frame_missing_a_view_is_refused_in_one_line(cell, tmp_path):
    root = cell
    folder = tmp_path / "gap"
    shutil.copytree(root / "good", folder)
    (folder / "frame_0003.view1.png").unlink()
    assert_user_error(run("commission", root / "header.pinb", folder, "-o", tmp_path / "x.pinb"),
                      "frame_0003", "lacks view 2", "frame_0003.view1.png")
    assert not (tmp_path / "x.pinb").exists()
