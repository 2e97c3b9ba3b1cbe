"""Two-view selection: the pair that sees every pin and whose measuring directions are farthest apart
wins; a pair that loses a pin in either view ranks below every pair that sees them all."""

import pytest

from service.bundle.contract import SCHEMA_VERSION
from service.core.config_schema import validate
from service.core.errors import UserError
from setup_tools.build.pose_selection import FULLY_VISIBLE, PinVisibility, PoseCandidate, select_pose
from setup_tools.build.view_pairs import pin_separations, rank_pairs
from setup_tools.cell.description import CELL_SCHEMA, cell_from_dict
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part

POSES = (("front", 0.0, 0.0), ("below20", 0.0, -20.0), ("right60", 60.0, 0.0), ("left30", -30.0, 0.0))


def _cell(*views):
    poses = [{"name": n, "view": {"azimuth_deg": az, "elevation_deg": el}} for n, az, el in views]
    return cell_from_dict(validate(CELL_SCHEMA, {"inspection_poses": poses}, source="test"), source="test")


def _candidate(name, part, visible=1.0):
    pins = tuple(PinVisibility(p.index, visible if p.index == 1 else 1.0, (0.0, 0.0, 0.0), {}) for p in part.pins)
    return PoseCandidate(name, "ok" if visible >= FULLY_VISIBLE else "occluded", pins, 300.0)


def test_the_pair_90_deg_apart_wins_and_pairs_on_one_line_of_sight_come_last():
    part = make_part("led5mm")
    cell = _cell(*POSES)
    grasp = default_grasp(part, cell.gripper)
    pairs = rank_pairs([_candidate(n, part) for n, _, _ in POSES], part, cell, grasp, fully_visible=FULLY_VISIBLE)
    assert pairs[0].names == ("right60", "left30") and pairs[0].separation_deg == pytest.approx(90.0, abs=1.0)
    # raising the camera does not turn its line of sight about a lead pointing down: no second direction
    assert pairs[-1].names == ("front", "below20") and pairs[-1].separation_deg < 1.0
    seps = pin_separations(part, cell, grasp, ("front", "right60"))
    assert set(seps) == {p.index for p in part.pins} and all(s == pytest.approx(60.0, abs=1.0) for s in seps.values())


def test_a_pair_that_loses_a_pin_ranks_below_the_pairs_that_see_them_all():
    part = make_part("led5mm")
    cell = _cell(*POSES)
    grasp = default_grasp(part, cell.gripper)
    cands = [_candidate(n, part, visible=0.6 if n == "left30" else 1.0) for n, _, _ in POSES]
    pairs = rank_pairs(cands, part, cell, grasp, fully_visible=FULLY_VISIBLE)
    assert pairs[0].names in {("front", "right60"), ("below20", "right60")}
    assert all("left30" in p.names for p in pairs[-3:]) and pairs[-1].visible == pytest.approx(0.6)


def test_views_are_checked_before_any_render():
    part = make_part("led5mm")
    cell = _cell(("front", 0.0, 0.0))
    grasp = default_grasp(part, cell.gripper)
    with pytest.raises(UserError, match="two views need at least two candidate poses"):
        select_pose(part, cell, grasp, views=2)
    with pytest.raises(UserError, match="2 view\\(s\\) asked for, 1 pose\\(s\\) named"):
        select_pose(part, _cell(*POSES), grasp, views=2, pose_name="front")


def test_build_with_two_views_picks_the_pair_90_deg_apart_and_shows_both(tmp_path):
    import cv2

    from service.bundle.archive import read_bundle
    from setup_tools.build.bundle_builder import build_bundle
    from setup_tools.cell.description import default_cell

    cell = default_cell()
    part = make_part("led5mm")
    report = build_bundle(part, cell, default_grasp(part, cell.gripper), tmp_path / "led.pinb", views=2,
                          hole_diameter_mm=0.9)
    sel = report.selection
    assert sel.views == ("left30", "right60") and report.pose == "left30 + right60"
    pair = sel.chosen_pair
    assert pair.separation_deg > 85 and pair.vector_guard_band_mm < 0.05 and not pair.poor
    table = report.text()
    assert "* left30 + right60" in table and "view pairs" in table
    assert sum(line.startswith("* ") for line in table.splitlines()) == 3  # two poses starred, one pair
    sheet = cv2.imread(str(report.sheet))
    assert sheet is not None and sheet.shape[0] > 2 * 480  # two rows of poses and the pair's line
    m = read_bundle(report.bundle).manifest
    assert m["schema_version"] == SCHEMA_VERSION and [v["name"] for v in m["views"]] == ["right60"]
    assert m["inspection"]["vector_guard_band_mm"] == pytest.approx(pair.vector_guard_band_mm)
    assert m["inspection_pose"]["selection"]["pair"]["views"] == ["left30", "right60"]
