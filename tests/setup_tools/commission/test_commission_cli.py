"""``pinspect-setup commission`` as an integrator runs it: frames of a look the set-up never rendered
(the held-out shading, the camera turned off its calibrated pose), bent parts among them, bad folders."""

import json
import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest
from command_line import assert_user_error, run

from service.bundle.archive import read_bundle
from service.bundle.contract import SCHEMA_VERSION
from service.core import transforms as T
from service.vision.match_parameters import DEFAULT
from service.vision.pipeline import Inspector
from setup_tools.build.bundle_builder import build_bundle
from setup_tools.build.pin_models import STANDARD_DISTURBANCES, across_sight_directions
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.commission.learn import MIN_FRAMES
from setup_tools.parts import make_part
from setup_tools.sim.appearance import AppearanceRange
from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set

CELL = default_cell()
TURN = (1.0, -1.0)  # deg: the real camera off its calibrated pose
GOOD = 14


def held_out_frames(part, grasp, out, *, frames, seed, bends=BendRange(), cell=CELL):
    """Frames as a real cell gives them: held-out shading, camera turned, the standard disturbances (``cell``'s
    look: the set-up's by default); only the images kept (an integrator's folder has no truth)."""
    spec = SimulationSpec(frames=frames, seed=seed, disturbances=STANDARD_DISTURBANCES, shading="heldout",
                          camera_turn_deg=TURN, jitter=1, bends=bends)
    simulate_set(part, cell, grasp, spec, out, show_progress=False)
    truth = {}
    for f in sorted(out.glob("frame_*.json")):
        truth[f.stem] = json.loads(f.read_text())
        f.unlink()
    (out / "set.json").unlink()
    return truth


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    root = tmp_path_factory.mktemp("commission")
    part = make_part("header_1x4")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, root / "header.pinb", hole_diameter_mm=1.2, version=1)
    held_out_frames(part, grasp, root / "good", frames=GOOD, seed=11)
    # three parts with pin 2 bent well over its limit, straight across the line of sight
    pin = part.pins[1]
    direction = across_sight_directions(part, CELL, CELL.pose(None), grasp, pin)[0]
    held_out_frames(part, grasp, root / "bent", frames=3, seed=12,
                    bends=BendRange(fraction=1.0, angle_deg=(14.0, 16.0), direction_deg=direction))
    return root, part, grasp


def test_commissions_on_frames_of_a_look_the_set_up_never_rendered(cell, tmp_path):
    root, _, _ = cell
    key = tmp_path / "key"
    assert run("keygen", "-o", key).returncode == 0
    out = tmp_path / "header-2.pinb"
    p = run("commission", root / "header.pinb", root / "good", "-o", out, "--sign-key", key, "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert (r["version"], r["from_version"], r["frames"], r["frames_used"], r["excluded"]) == (2, 1, GOOD, GOOD, [])
    assert r["after"]["accepted"] == GOOD and r["changes"]
    b = read_bundle(out, trusted_keys=(bytes.fromhex((tmp_path / "key.pub").read_text().strip()),))
    c = b.manifest["commissioning"]
    assert b.manifest["schema_version"] == SCHEMA_VERSION and b.version == 2 and b.signed_by
    assert c["frames_used"] == GOOD and len(c["frame_sha256"]) == GOOD and len(set(c["frame_sha256"])) == GOOD
    assert [q["index"] for q in c["pins"]] == [1, 2, 3, 4] and all(q["seen_share"] == 1.0 for q in c["pins"])
    # what it learned is what the device reads: the guard band leaves every pin its accept margin
    guard = b.manifest["inspection"]["guard_band_mm"]
    assert all(q["straight_max_mm"] < p["allowed_deviation_mm"] - guard for q, p in zip(c["pins"], b.manifest["pins"]))
    # the text report names the source and the changes
    text = run("commission", root / "header.pinb", root / "good", "-o", tmp_path / "again.pinb")
    assert text.returncode == 0 and "from v1" in text.stdout and "guard band" in text.stdout


def test_bent_parts_among_the_frames_are_left_out_not_learned(cell, tmp_path):
    root, _, _ = cell
    mixed = tmp_path / "mixed"
    shutil.copytree(root / "good", mixed)
    for f in sorted((root / "bent").glob("*.png")):
        shutil.copy(f, mixed / f"bent_{f.name}")
    p = run("commission", root / "header.pinb", mixed, "-o", tmp_path / "c.pinb", "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert sorted(e["frame"] for e in r["excluded"]) == ["bent_frame_0000", "bent_frame_0001", "bent_frame_0002"]
    assert all("reads bent" in e["reason"] for e in r["excluded"]), r["excluded"]
    assert r["frames_used"] == GOOD


def test_bad_images_folders_get_one_line(cell, tmp_path):
    root, _, _ = cell
    bundle = root / "header.pinb"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_user_error(run("commission", bundle, empty, "-o", tmp_path / "x.pinb"), "no frames")
    assert_user_error(run("commission", bundle, tmp_path / "missing", "-o", tmp_path / "x.pinb"), "not a folder")
    small = tmp_path / "small"
    shutil.copytree(root / "good", small)
    cv2.imwrite(str(small / "frame_9999.png"), np.zeros((480, 640), np.uint8))
    assert_user_error(run("commission", bundle, small, "-o", tmp_path / "x.pinb"), "frame_9999.png", "640x480", "1920x1080")
    few = tmp_path / "few"
    few.mkdir()
    for f in sorted((root / "good").glob("*.png"))[:MIN_FRAMES - 3]:
        shutil.copy(f, few / f.name)
    assert_user_error(run("commission", bundle, few, "-o", tmp_path / "x.pinb"), f"needs at least {MIN_FRAMES}")
    assert not (tmp_path / "x.pinb").exists()


def test_frames_of_another_part_are_refused(cell, tmp_path):
    root, _, _ = cell
    led = make_part("led5mm")
    held_out_frames(led, default_grasp(led, CELL.gripper), tmp_path / "led", frames=GOOD, seed=13)
    p = run("commission", root / "header.pinb", tmp_path / "led", "-o", tmp_path / "x.pinb")
    assert_user_error(p)
    assert "frames show a straight part the bundle finds" in p.stderr or "no accept margin" in p.stderr


def test_a_capacitors_second_search_runs_only_where_it_gives_the_better_answer(tmp_path):
    """Under a random look a radial capacitor's right poses score 0.83-0.97 in its first search, and its second
    search moves them before the polish but seldom betters the answer: a threshold learned from the search's own
    moves ran it on 64 % of the cell's frames.  Learned from the answers (straight parts: the better one reads
    its pins straighter), it runs on at most one of ten other frames, with the decisions and, within 0.01 mm,
    the tips' error that a second search on every frame gives."""
    part = make_part("cap_radial")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, tmp_path / "cap.pinb", version=1)
    real = replace(CELL, lighting=AppearanceRange().draw(np.random.default_rng([27, 1]),
                                                          replace(CELL.lighting, model="heldout")))
    held_out_frames(part, grasp, tmp_path / "good", frames=GOOD, seed=31, cell=real)
    truth = held_out_frames(part, grasp, tmp_path / "other", frames=10, seed=32, cell=real)
    p = run("commission", tmp_path / "cap.pinb", tmp_path / "good", "-o", tmp_path / "cap-2.pinb", "--json")
    assert p.returncode == 0, p.stderr
    bundle = read_bundle(tmp_path / "cap-2.pinb")
    always, learned = Inspector(bundle.with_search(second_search_below=1.01)), Inspector(bundle)
    second = 0
    for name, t in truth.items():
        image = cv2.imread(str(tmp_path / "other" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        a, b = learned.inspect(image), always.inspect(image)
        second += "match_second_search" in a.timings_ms
        assert (a.code, [q.ok for q in a.pins]) == (b.code, [q.ok for q in b.pins]), (name, a.message, b.message)
        error = [np.linalg.norm(_tips_error(learned, r, t["g_T_obj"]), axis=1).max() for r in (a, b)]
        assert error[0] <= error[1] + 0.01, (name, error)
    assert second <= 1, (second, bundle.manifest["search"]["second_search_below"])


@pytest.fixture(scope="module")
def de9(tmp_path_factory):
    """A DE-9 bundle, 20 held-out frames of it (with their truth) and the bundle commissioned on them."""
    root = tmp_path_factory.mktemp("de9")
    part = make_part("dsub9")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, root / "dsub9.pinb", hole_diameter_mm=1.1, version=1)
    truth = held_out_frames(part, grasp, root / "good", frames=20, seed=21)
    p = run("commission", root / "dsub9.pinb", root / "good", "-o", root / "dsub9-2.pinb", "--json")
    assert p.returncode == 0, p.stderr
    images = {f.stem: cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in sorted((root / "good").glob("*.png"))}
    return root, json.loads(p.stdout), truth, images


def _tips_error(inspector, result, truth_g_T_obj):
    """(P, 3) mm: where the true tips lie in the measured object frame, against the model's tips."""
    tips = np.array([q.tip_mm for q in inspector.pins])
    return T.apply(T.invert(np.reshape(result.g_T_obj, (4, 4))) @ np.asarray(truth_g_T_obj), tips) - tips


def test_a_de9_commissions_and_read_against_its_pins_its_pose_goes_to_the_tips(de9):
    """Commissioned on held-out frames, a DE-9 accepts every straight part of the cell, the second search rare.
    Read against the other pins (what commissioning chooses where the pose scatters by more than the 0.05 mm
    allowance: the benchmark's random looks; here the fitted turn leaves the pose a margin), the pose is moved
    to where the tips are: across the leads by their common shift, along them to where they end."""
    root, r, truth, images = de9
    assert r["after"]["accepted"] == r["frames_used"] >= 18, r["after"]
    bundle = read_bundle(root / "dsub9-2.pinb")
    m = bundle.manifest
    gate = m["search"]["second_search_below"]
    assert gate is None or gate < DEFAULT.second_search_below
    # the commissioned bundle on the cell's frames: every straight part accepted, the second search rare
    ins = Inspector(bundle)
    results = {name: ins.inspect(image) for name, image in images.items()}
    assert all(x.accept for x in results.values()), [x.message for x in results.values() if not x.accept]
    assert sum("match_second_search" in x.timings_ms for x in results.values()) <= 1, [x.match_score for x in results.values()]
    # against the pins the tips' error, across the leads and along them, is smaller than the pose's own
    # (mean over the leads' errors, mm: 0.0056 against 0.0070 when written)
    as_posed = Inspector(replace(bundle, manifest={**m, "inspection": {**m["inspection"], "pin_reference": "pose"}}))
    to_pins = Inspector(replace(bundle, manifest={**m, "inspection": {**m["inspection"], "pin_reference": "pins"}}))

    def error(inspector, name):
        e = _tips_error(inspector, inspector.inspect(images[name]), truth[name]["g_T_obj"])
        return float(np.mean(np.linalg.norm(e, axis=1)))

    moved = np.mean([error(to_pins, n) for n in images])
    posed = np.mean([error(as_posed, n) for n in images])
    assert moved < 0.9 * posed, (moved, posed)


def test_a_de9s_camera_turn_across_its_leads_comes_from_their_tip_ends(de9):
    """The camera turned across the leads (its elevation, the leads running down the image) shifts the body
    against the tips along the leads, which the across-pin readings barely see (fitted +0.43 deg against the
    true -1.0 before, -1.03 now); the leads' tip ends see it: the tips' error along the leads is under 0.02 mm
    (0.002 mm when written)."""
    root, r, truth, images = de9
    bundle = read_bundle(root / "dsub9-2.pinb")
    azimuth, elevation = bundle.manifest["commissioning"]["camera_turn_deg"]
    assert abs(azimuth - TURN[0]) < 0.3 and abs(elevation - TURN[1]) < 0.3, (azimuth, elevation)
    ins = Inspector(bundle)
    axes = np.array([(q.tip_mm - q.base_mm) / q.length_mm for q in ins.pins])
    along = [float(np.mean(np.einsum("ij,ij->i", _tips_error(ins, ins.inspect(image), truth[name]["g_T_obj"]), axes)))
             for name, image in images.items()]
    assert np.mean(np.abs(along)) < 0.02, along
