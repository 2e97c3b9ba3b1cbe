"""Pin-check set-up and evaluation: guard band and cut-offs derived at build, one rule across parts, the
statistics the benchmark reports, and ``pinspect-setup evaluate --json``."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from service.bundle.archive import read_bundle
from service.vision.pins.scores import METHODS
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES, cutoff
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.sim.evaluate import PIN_METHODS, evaluate_set, method_summary, part_class, roc_auc
from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set

CELL = default_cell()
PARTS = (("header_1x4", 1.2), ("to220", None))  # two part types, one rule


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    """Per part: its bundle, a straight set and a set with one pin bent across the line of sight (obj +-x
    in the front view) by 1.5..3x its limit, standard disturbances; evaluated by the device pipeline."""
    root = tmp_path_factory.mktemp("pin_eval")
    out = {}
    for k, (name, hole) in enumerate(PARTS):
        part = make_part(name)
        grasp = default_grasp(part, CELL.gripper)
        (root / name).mkdir()
        build_bundle(part, CELL, grasp, root / name / "b.pinb", hole_diameter_mm=hole)
        bundle = read_bundle(root / name / "b.pinb")
        pins = bundle.manifest["pins"]
        ratio = [p["allowed_deviation_mm"] / np.linalg.norm(np.subtract(p["tip_mm"], p["base_mm"])) for p in pins]
        angles = (math.degrees(math.asin(1.5 * max(ratio))), math.degrees(math.asin(3.0 * min(ratio))))
        rows = []
        for kind, bends in (("straight", BendRange()), ("bent", BendRange(fraction=1.0, angle_deg=angles, direction_deg=180.0 * k))):
            spec = SimulationSpec(frames=4, seed=40 + 2 * k + (kind == "bent"), disturbances=STANDARD_DISTURBANCES, bends=bends)
            simulate_set(part, CELL, grasp, spec, root / name / kind, show_progress=False)
            rows += evaluate_set(bundle, root / name / kind, show_progress=False)["frames_detail"]
        out[name] = {"bundle": bundle, "rows": rows, "root": root / name}
    return out


def test_build_derives_guard_band_and_a_cut_off_per_method(sets):
    for name, d in sets.items():
        inspection = d["bundle"].manifest["inspection"]
        limit = min(p["allowed_deviation_mm"] for p in d["bundle"].manifest["pins"])
        assert inspection["method"] == "metric" and "guard band" in inspection["rule"]
        assert 0 < inspection["guard_band_mm"] < limit / 2, (name, inspection["guard_band_mm"])
        setup = inspection["setup"]
        assert setup["straight_max_mm"] < limit - inspection["guard_band_mm"]
        detected, total = map(int, setup["limit_bends_detected"].split("/"))
        assert detected == total > 0, setup  # a bend of exactly the limit across the line of sight is rejected
        for m in METHODS:
            c = inspection["cutoffs"][m]
            assert c["cutoff"] is not None and 0 <= c["cutoff"] <= 1, (name, m, c)
        for p in d["bundle"].manifest["pins"]:
            accept = inspection["cutoffs"]["metric"]["accept_at_most_mm"][str(p["index"])]
            assert accept == pytest.approx(p["allowed_deviation_mm"] - inspection["guard_band_mm"])


def test_one_rule_accepts_every_straight_part_and_rejects_every_in_view_bend(sets):
    pooled = []
    for name, d in sets.items():
        found = [r for r in d["rows"] if r.get("pins")]
        assert len(found) == len(d["rows"]), name
        classes = [part_class(r["pins"]) for r in found]
        assert classes.count("straight") == 4 and classes.count("bent") == 4, (name, classes)
        for r, c in zip(found, classes):
            assert r["rejected"] == (c == "bent"), (name, r["index"], [p["scores"]["metric"] for p in r["pins"]])
        s = method_summary(found)["metric"]
        assert s["margin"] > 0 and s["auc"] == 1.0 and s["false_rejects"] == 0 and s["misses"] == 0, (name, s)
        pooled += found
    # the metric's score (deviation over the accept limit) is one scale for all parts: pooled, it still separates
    assert method_summary(pooled)["metric"]["margin"] > 0


def test_in_view_deviation_and_angle_to_the_line_of_sight_come_from_the_truth(sets):
    bent = [p for r in sets["header_1x4"]["rows"] for p in r["pins"] if p["tip_deviation_mm"] > 0]
    assert len(bent) == 4
    for p in bent:  # bent straight across the line of sight: all of it is in view
        assert p["in_view_mm"] == pytest.approx(p["tip_deviation_mm"], rel=0.02)
        assert p["sight_angle_deg"] > 80
        assert p["scores"]["metric"] > 1 and not p["ok"]


def test_roc_auc_is_the_mann_whitney_statistic():
    rng = np.random.default_rng(3)
    s, b = np.round(rng.normal(1.0, 1.0, 40), 1), np.round(rng.normal(0.0, 1.0, 30), 1)  # rounded: with ties
    pairs = (s[:, None] > b[None, :]).mean() + 0.5 * (s[:, None] == b[None, :]).mean()
    assert roc_auc(s, b) == pytest.approx(pairs)
    assert roc_auc([2, 3], [0, 1]) == 1.0 and roc_auc([0, 1], [2, 3]) == 0.0


def test_cut_off_lies_midway_when_separated_else_at_the_fewest_errors():
    c = cutoff([0.9, 0.95, 1.0], [0.5, 0.7])
    assert c["separated_at_setup"] and c["cutoff"] == pytest.approx(0.8) and c["margin"] == pytest.approx(0.2)
    c = cutoff([0.6, 0.9, 1.0], [0.5, 0.7, 0.8])
    assert not c["separated_at_setup"]
    errors = sum(x < c["cutoff"] for x in (0.6, 0.9, 1.0)) + sum(x >= c["cutoff"] for x in (0.5, 0.7, 0.8))
    assert errors == 1
    assert cutoff([None], [0.5])["cutoff"] is None


def test_evaluate_cli_reports_every_pin_method(sets):
    d = sets["header_1x4"]
    p = subprocess.run([sys.executable, "-m", "setup_tools.cli", "evaluate", str(d["bundle"].path), str(d["root"] / "bent"), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)["summary"]["pin_methods"]
    assert summary["parts"] == {"straight": 0, "bent": 4, "other": 0}
    for m in PIN_METHODS:
        assert set(summary[m]) >= {"margin", "auc", "false_rejects", "misses"}
    assert summary["metric"]["misses"] == 0
