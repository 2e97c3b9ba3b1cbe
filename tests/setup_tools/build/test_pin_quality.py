"""Set-up knows the measurement's quality: the pin models' guard band at a pose against the pins' allowed
deviation.  led5mm seen 30 deg from the side with tight 0.53 mm holes: guard band ~0.009 mm, allowed 0.015 mm
(from the front: ~0.003 mm)."""

import json
import subprocess
import sys

import pytest

from service.bundle.archive import read_bundle
from service.core.config_schema import validate
from setup_tools.build.pin_models import pins_with_limits
from setup_tools.build.pin_quality import POOR_ACCEPT_SHARE
from setup_tools.build.pose_selection import select_pose
from setup_tools.cell.description import CELL_SCHEMA, cell_from_dict
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part


def _build(*args):
    return subprocess.run([sys.executable, "-m", "setup_tools.cli", "build", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_a_pose_that_would_reject_straight_parts_is_refused_unless_allowed(tmp_path):
    out = tmp_path / "led.pinb"
    p = _build("led5mm", "--pose", "right30", "-o", out, "--hole-diameter", 0.53)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    for fragment in ("pose 'right30' would measure pins 1, 2 poorly", "pin 1 guard band 0.", "allowed deviation 0.015 mm",
                     "another pose", "--hole-diameter", "--allow-poor-pins"):
        assert fragment in lines[0], lines[0]
    assert not out.exists() and (tmp_path / "led.poses.png").is_file()

    p = _build("led5mm", "--pose", "right30", "-o", out, "--hole-diameter", 0.53, "--allow-poor-pins", "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    manifest = read_bundle(out).manifest
    guard = manifest["inspection"]["guard_band_mm"]
    accept = manifest["inspection"]["cutoffs"]["metric"]["accept_at_most_mm"]
    assert [q["index"] for q in r["poor_pins"]] == [1, 2]
    for q in r["poor_pins"]:  # the listed numbers are the bundle's own
        assert q["guard_band_mm"] == pytest.approx(guard, abs=1e-4) and q["allowed_deviation_mm"] == pytest.approx(0.015)
        assert q["accept_at_most_mm"] == pytest.approx(accept[str(q["index"])], abs=1e-4)
        assert q["accept_at_most_mm"] < POOR_ACCEPT_SHARE * q["allowed_deviation_mm"]
    assert r["pose_selection"]["candidates"][0]["guard_band_mm"] == pytest.approx(guard, abs=1e-4)
    assert any("--allow-poor-pins" in w and "pin 1 guard band" in w for w in r["warnings"])


def test_selection_passes_over_a_pose_that_measures_poorly():
    """Both poses show the LED's leads whole; the first in the cell's order measures them poorly."""
    cell = cell_from_dict(validate(CELL_SCHEMA, {"inspection_poses": [
        {"name": "right30", "view": {"azimuth_deg": 30}}, {"name": "front", "view": {}}]}, source="test"), source="test")
    part = make_part("led5mm")
    sel = select_pose(part, cell, default_grasp(part, cell.gripper), pins=pins_with_limits(part, 0.53))
    left, front = sel.candidates
    assert left.status == front.status == "ok" and left.pin_image_px == pytest.approx(front.pin_image_px, rel=0.05)
    assert left.quality.poor and not front.quality.poor and sel.chosen == "front", sel.table()
    assert front.quality.guard_band_mm < 0.5 * left.quality.guard_band_mm and sel.quality_problem() is None
    assert "POOR" in sel.table().splitlines()[2] and sel.to_dict()["candidates"][0]["quality"]["poor_pins"] == [1, 2]
