"""Pin segmentation: the shipped ONNX network end to end, the label rule, training, bad input.

Real components throughout: the committed network through onnxruntime, real KiCad
STEP models (Debian kicad-packages3d, installed by scripts/bootstrap.sh), and a
real (tiny) training run exported to ONNX.
"""

import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from service.core import transforms as T
from service.core.errors import UserError
from setup_tools.cad.export import export_mesh
from setup_tools.cad.loading import read_cad
from setup_tools.cad.mesh import BODY, METAL, PLASTIC, UNLABELLED, PartMesh
from setup_tools.cell.description import GripperSpec
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part
from setup_tools.parts.bending import PinBend, bend_pins
from setup_tools.segmentation import DEFAULT_MODEL, SPLIT_FILE
from setup_tools.segmentation.dataset import ALLOWED_LIBRARIES, KICAD_ROOT, kicad_model, load_split
from setup_tools.segmentation.evaluate import score_points
from setup_tools.segmentation.instances import grasp_insertion_direction, segment_part
from setup_tools.segmentation.labels import cad_pin_labels

DATA = Path(__file__).resolve().parents[2] / "data"
needs_kicad = pytest.mark.skipif(not KICAD_ROOT.is_dir(), reason="kicad-packages3d not installed (make kicad-models)")


def matched(found, truth, *, tol_mm):
    """Each true pin has exactly one found pin whose tip lies within tol_mm of its tip."""
    tips = np.array([p.tip_mm for p in found])
    return all(np.sum(np.linalg.norm(tips - t.tip_mm, axis=1) < tol_mm) == 1 for t in truth)


@pytest.mark.parametrize("name", ["led5mm", "header_1x4", "header_2x5", "dsub9"])
def test_paper_parts_exact_pins_with_geometry(name):
    part = make_part(name)
    unlabelled = replace(part, face_labels=np.full(len(part.faces), UNLABELLED), pins=())
    seg = segment_part(unlabelled)
    assert len(seg.pins) == part.pin_count
    assert matched(seg.pins, part.pins, tol_mm=0.5)
    for pin in seg.pins:
        truth = min(part.pins, key=lambda t: np.linalg.norm(t.tip_mm - pin.tip_mm))
        assert pin.axis @ truth.axis > 0.995  # pointing down the lead, base at the body
        assert abs(pin.length_mm - truth.length_mm) < 0.6
        assert abs(pin.diameter_mm - truth.diameter_mm) < 0.15
    # the labelled mesh is usable like a procedural part: pin faces labelled k and metal
    labels = set(np.unique(seg.part.face_labels).tolist())
    assert labels == {BODY, *range(1, part.pin_count + 1)}
    assert np.all(seg.part.face_materials[seg.part.face_labels > 0] == METAL)


@pytest.mark.wallclock
def test_segmenting_a_paper_part_takes_under_10_s():
    part = make_part("dsub9")
    assert segment_part(replace(part, face_labels=np.full(len(part.faces), UNLABELLED), pins=())).seconds < 10


def test_bent_and_long_leads():
    part = make_part("led5mm", lead_lengths_mm=(30.0, 22.0))
    bent = bend_pins(part, [PinBend(1, 20.0, 90.0)]).mesh
    seg = segment_part(replace(bent, face_labels=np.full(len(bent.faces), UNLABELLED), pins=()))
    assert len(seg.pins) == 2
    assert matched(seg.pins, bent.pins, tol_mm=0.6)
    tilted = min(seg.pins, key=lambda p: p.axis[2] * -1)
    assert np.degrees(np.arccos(-tilted.axis[2])) == pytest.approx(20.0, abs=3.0)


def test_forty_pin_header():
    part = make_part("header_1x40")
    seg = segment_part(part)
    assert len(seg.pins) == 40
    assert matched(seg.pins, part.pins, tol_mm=0.5)
    bases_x = [p.base_mm[0] for p in seg.pins]
    assert bases_x == sorted(bases_x)  # numbered along the row


@needs_kicad
@pytest.mark.parametrize("library,model", [
    ("LED_THT", "LED_D5.0mm"),
    ("Connector_PinHeader_2.54mm", "PinHeader_2x05_P2.54mm_Vertical"),
    # 7 of 9 tails before long faces with pin corners were checked at their edge midpoints
    ("Connector_Dsub", "DSUB-9_Male_Vertical_P2.77x2.84mm"),
    ("Package_DIP", "DIP-8_W7.62mm"),
])
def test_kicad_models_pin_counts(library, model, tmp_path):
    path = KICAD_ROOT / f"{library}.3dshapes" / f"{model}.step"
    truth = kicad_model(library, path, cache_dir=tmp_path)
    assert truth.labelled
    seg = segment_part(read_cad(path).part)
    assert len(seg.pins) == truth.pin_count
    for pin in seg.pins:
        assert pin.axis[2] < -0.95  # KiCad leads hang along -z
        assert pin.tip_mm[2] < -1.5  # trimmed 2-4 mm below the board


@needs_kicad
def test_lead_axes_and_widths_come_from_the_leads_own_sides(tmp_path):
    """A Phoenix MSTB lead's tip tapers on one side: fitted with its taper, its axis tilted 1-2.8 deg off
    the -z KiCad draws it along; a KiCad MKT capacitor's leads are one solid with its body: the truth fitted
    to that whole solid was the body's 3.3 mm, not the 0.5 mm lead below the board."""
    from setup_tools.segmentation.evaluate import pin_errors, truth_pins

    path = KICAD_ROOT / "Connector_Phoenix_MSTB.3dshapes/PhoenixContact_MSTBV_2,5_12-GF_1x12_P5.00mm_Vertical_ThreadedFlange.step"
    seg = segment_part(read_cad(path).part)
    assert len(seg.pins) == 12
    assert max(np.degrees(np.arccos(-p.axis[2])) for p in seg.pins) < 0.5
    mkt = kicad_model("Capacitor_THT", KICAD_ROOT / "Capacitor_THT.3dshapes/C_Rect_L9.0mm_W3.3mm_P7.50mm_MKT.step",
                      cache_dir=tmp_path)
    truth = truth_pins(mkt)
    assert len(truth) == 2 and all(0.4 < width < 0.6 for _, _, width in truth)
    angles, widths = pin_errors(list(segment_part(mkt.part()).pins), truth)
    assert max(angles) < 0.5 and max(widths) < 0.05


@needs_kicad
def test_label_rule_on_kicad_models(tmp_path):
    led = kicad_model("LED_THT", KICAD_ROOT / "LED_THT.3dshapes/LED_D5.0mm.step", cache_dir=tmp_path)
    assert (led.pin_count, led.cut_z) == (2, pytest.approx(3.0))  # leads from the 3 mm stand-off down
    header = kicad_model("Connector_PinHeader_2.54mm",
                         KICAD_ROOT / "Connector_PinHeader_2.54mm.3dshapes/PinHeader_1x04_P2.54mm_Vertical.step",
                         cache_dir=tmp_path)
    assert (header.pin_count, header.cut_z) == (4, 0.0)  # tails only, not the mating posts
    rng = np.random.default_rng(0)
    points, _, instance, _ = header.sample(4000, rng=rng)
    assert np.all(points[instance > 0, 2] < 0) and np.unique(instance).tolist() == [0, 1, 2, 3, 4]


def test_label_rule_on_shipped_step():
    part = read_cad(DATA / "two_lead_component.step").part
    face_instance, cut, unexplained = cad_pin_labels(part)
    assert (int(face_instance.max()), cut, unexplained) == (2, 0.0, 0.0)
    # the same body with a wide peg under the board: labels undefined, the model is left out
    peg = make_box((3.0, 3.0, 2.0), (0.0, 0.0, -1.0))
    merged = PartMesh("pegged", np.vstack([part.vertices_mm, peg.vertices_mm]),
                      np.vstack([part.faces, peg.faces + len(part.vertices_mm)]),
                      np.full(len(part.faces) + 12, UNLABELLED), np.full(len(part.faces) + 12, PLASTIC),
                      face_groups=np.concatenate([part.face_groups, np.full(12, part.face_groups.max() + 1)]))
    assert cad_pin_labels(merged)[2] > 0


def test_split_file_is_fixed_and_only_uses_allowed_libraries():
    split = load_split(SPLIT_FILE)
    assert set(split["libraries"]) == set(ALLOWED_LIBRARIES)
    for part in split["libraries"].values():
        chosen = len(part["train"]) + len(part["test"])
        assert len(part["test"]) >= 0.15 * chosen and not set(part["train"]) & set(part["test"])


def test_grasp_keeps_pins_along_insertion_direction():
    part = make_part("header_1x4")
    grasp = default_grasp(part, GripperSpec())
    assert np.allclose(grasp_insertion_direction(grasp.g_T_obj), [0, 0, -1])
    assert len(segment_part(part, insertion_direction=grasp_insertion_direction(grasp.g_T_obj)).pins) == 4
    sideways = T.rot_x(np.pi / 2) @ grasp.g_T_obj  # g's -y now along the object's +/-y: no pin fits
    seg = segment_part(part, insertion_direction=grasp_insertion_direction(sideways))
    assert (len(seg.pins), len(seg.dropped_pins)) == (0, 4)
    assert np.all(seg.part.face_labels == BODY)


def make_box(extents, centre):
    import trimesh

    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    n = len(m.faces)
    return PartMesh("box", m.vertices, m.faces, np.full(n, UNLABELLED), np.full(n, PLASTIC))


def test_mesh_without_pins_gives_zero_pins_and_a_warning(caplog):
    with caplog.at_level(logging.WARNING):
        seg = segment_part(make_box((10.0, 6.0, 4.0), (0.0, 0.0, 2.0)))
    assert seg.pins == () and seg.warnings
    assert "no pins found" in caplog.text
    assert "--insertion-axis" in seg.refusal() and "--pins" in seg.refusal()  # what to give, in one line


def test_cli_takes_a_minus_axis_after_its_flag_and_says_each_warning_once(tmp_path):
    """``--insertion-axis -z`` is the form a user types (argparse alone took ``-z`` for an option); a
    warning of the segmentation is one line of the report, not once more through logging on stderr."""
    import subprocess
    import sys

    box = export_mesh(make_box((10.0, 6.0, 4.0), (0.0, 0.0, 2.0)), tmp_path / "box.stl")
    done = subprocess.run([sys.executable, "-c", "from setup_tools.cli import main; raise SystemExit(main())",
                           "segment", str(box), "--units", "mm", "--insertion-axis", "-z", "--seating-z", "0",
                           "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "leads along -z" in done.stdout or "leads along [" in done.stdout
    assert (done.stdout + done.stderr).count("no pins found") == 1, done.stdout + done.stderr


def test_mesh_units_come_from_its_leads_and_a_wrong_size_is_refused(tmp_path, capsys):
    """A file that states no units is read in the unit its leads' widths say (metres, inches); a mesh whose
    size is no THT part's in mm is refused in one line naming the units, not segmented for minutes."""
    from setup_tools.cad.loading import read_cad
    from setup_tools.cli import main

    led = make_part("led5mm")
    with pytest.raises(UserError, match="metres or inches"):
        segment_part(replace(led, vertices_mm=led.vertices_mm / 1000.0))
    with pytest.raises(UserError, match="--units"):
        segment_part(replace(led, vertices_mm=led.vertices_mm * 25.4))
    for unit, scale in (("m", 1000.0), ("in", 25.4)):
        stl = export_mesh(replace(led, vertices_mm=led.vertices_mm / scale), tmp_path / f"led_in_{unit}.stl")
        loaded = read_cad(stl)
        assert (loaded.units, loaded.units_source) == (unit, "geometry")
        np.testing.assert_allclose(loaded.part.bounds_mm(), led.bounds_mm(), atol=1e-3)
        assert main(["segment", str(stl), "--out", str(tmp_path), "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["pin_count"] == 2
        assert 24 < report["pins"][0]["length_mm"] < 29
    assert Path(report["ply"]).stat().st_size > 0 and Path(report["png"]).stat().st_size > 0
    mm = export_mesh(led, tmp_path / "led_in_mm.stl")
    assert read_cad(mm).units == "mm"


def test_cli_errors_are_one_line(tmp_path, capsys):
    from setup_tools.cli import main

    assert main(["segment", str(tmp_path / "missing.step")]) == 2
    err = capsys.readouterr().err
    assert "missing.step" in err and len(err.strip().splitlines()) == 1
    assert main(["segment", "led5mm", "--model", str(tmp_path / "none.onnx")]) == 2
    assert "none.onnx" in capsys.readouterr().err


def test_scores():
    truth = np.array([0, 0, 1, 1, 2, 2])
    assert score_points(truth, truth) == (6, 2, 2, 2, 2.0)
    merged = np.array([0, 0, 1, 1, 1, 1])  # two pins found as one
    correct, t, p, m, iou = score_points(truth, merged)
    assert (correct, t, p, m) == (6, 2, 1, 1) and iou == pytest.approx(0.5)


def test_smoke_training_exports_a_loadable_onnx(tmp_path):
    pytest.importorskip("torch", reason="training needs the train extra (torch CPU build)")
    from setup_tools.segmentation.dataset import procedural_model, random_procedural_part
    from setup_tools.segmentation.infer import PinNet
    from setup_tools.segmentation.train import TrainConfig, train

    config = TrainConfig(steps=2, batch=2, points=256, validate_every=1, width=16, layers=2)
    validation = [procedural_model(random_procedural_part(np.random.default_rng(1)))]
    summary = train(config=config, kicad=[], validation=validation, out_onnx=tmp_path / "tiny.onnx",
                    work_dir=tmp_path / "work", show_log=False)
    assert summary["steps"] == 2 and (tmp_path / "work" / "best.pt").exists()
    net = PinNet(tmp_path / "tiny.onnx")
    points, normals, _, _ = validation[0].sample(700, rng=np.random.default_rng(0))  # not the export size
    p = net.pin_probability(points, normals, turns_rad=(0.0, 1.0))
    assert p.shape == (700,) and np.all((p >= 0) & (p <= 1))
    assert len(segment_part(make_part("header_1x4"), model=tmp_path / "tiny.onnx").part.faces) > 0


def test_shipped_model_is_small_and_current_opset():
    import onnx

    assert DEFAULT_MODEL.stat().st_size <= 10 * 2**20
    model = onnx.load(str(DEFAULT_MODEL))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17


class ColumnOracle:
    """A stand-in for the network: pin exactly inside the given x-y squares (object frame) below z = 0.01 mm;
    it is given the network's frame (``net_T_obj``) to see them in."""

    k, points = 16, 2048

    def __init__(self, squares, net_T_obj):
        self.squares = squares  # [(x, y, half side)]
        self.obj_T_net = np.linalg.inv(net_T_obj)

    def pin_probability(self, points_mm, normals, *, turns_rad=(0.0,)):
        points_mm = points_mm @ self.obj_T_net[:3, :3].T + self.obj_T_net[:3, 3]
        inside = [(np.abs(points_mm[:, 0] - x) <= h) & (np.abs(points_mm[:, 1] - y) <= h) for x, y, h in self.squares]
        return (np.any(inside, axis=0) & (points_mm[:, 2] <= 0.01)).astype(np.float64)


def test_a_body_face_spanning_two_leads_does_not_join_them_and_stubs_are_no_pins(monkeypatch):
    """Two 3 mm leads whose tops are joined by one body quad (every corner on a lead, as a KiCad body
    bottom spanning from hole to hole), and a 0.5 mm stub: two pins, not one, and no stub."""
    from setup_tools.segmentation import instances

    leads = [make_box((0.5, 0.5, 3.0), (x, 0.0, -1.5)) for x in (0.0, 2.5)]
    stub = make_box((0.4, 0.4, 0.5), (1.25, 2.0, -0.25))
    body = make_box((5.0, 3.0, 2.0), (1.25, 0.0, 1.5))
    bridge_v = np.array([[-0.25, -0.25, 0.0], [2.25, -0.25, 0.0], [2.25, 0.25, 0.0], [-0.25, 0.25, 0.0]])
    vertices = [m.vertices_mm for m in (*leads, stub, body)] + [bridge_v]
    faces, offset = [], 0
    for v, f in zip(vertices, [m.faces for m in (*leads, stub, body)] + [np.array([[0, 1, 2], [0, 2, 3]])]):
        faces.append(f + offset)
        offset += len(v)
    n = sum(len(f) for f in faces)
    part = PartMesh("bridged", np.vstack(vertices), np.vstack(faces), np.full(n, UNLABELLED), np.full(n, PLASTIC))
    from setup_tools.segmentation.part_frame import part_frame

    oracle = ColumnOracle([(0.0, 0.0, 0.3), (2.5, 0.0, 0.3), (1.25, 2.0, 0.25)], part_frame(part).net_T_obj)
    monkeypatch.setattr(instances, "load_net", lambda _path: oracle)
    seg = segment_part(part)
    assert len(seg.pins) == 2
    assert sorted(round(float(p.tip_mm[0]), 1) for p in seg.pins) == [0.0, 2.5]
    assert all(abs(p.length_mm - 3.0) < 0.3 for p in seg.pins)


def test_spanning_pins_counts_one_pin_found_for_two_leads():
    from setup_tools.segmentation.evaluate import spanning_pins

    truth = np.array([0, 0, 1, 1, 1, 2, 2, 2, 3, 3])
    assert spanning_pins(truth, truth) == 0
    assert spanning_pins(truth, np.array([0, 0, 1, 1, 1, 1, 1, 1, 2, 2])) == 1  # leads 1 and 2 as one pin
    assert spanning_pins(truth, np.array([0, 1, 1, 1, 1, 2, 2, 2, 3, 3])) == 0  # a body point is no lead
