"""Pins by hand (``segment --pins``), and the warnings for pin sets that look wrong."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from service.core.errors import UserError
from setup_tools.cad.export import export_mesh
from setup_tools.cad.loading import read_cad
from setup_tools.cad.mesh import BODY, METAL, UNLABELLED
from setup_tools.parts import make_part
from setup_tools.segmentation.checks import pin_warnings
from setup_tools.segmentation.instances import segment_part
from setup_tools.segmentation.labels import cad_pin_labels
from setup_tools.segmentation.pins_file import load_pins_file

DATA = Path(__file__).resolve().parents[2] / "data"


def write_pins(path, pins):
    rows = [{"base_mm": [float(x) for x in p.base_mm], "tip_mm": [float(x) for x in p.tip_mm],
             "diameter_mm": float(p.diameter_mm)} for p in pins]
    path.write_text(yaml.safe_dump({"pins": rows}))
    return path


def test_segmented_pins_written_and_read_back(tmp_path):
    truth = make_part("header_1x4")
    part = replace(truth, face_labels=np.full(len(truth.faces), UNLABELLED), pins=())
    seg = segment_part(part)
    loaded = load_pins_file(write_pins(tmp_path / "pins.yaml", seg.pins), part)
    assert len(loaded.pins) == 4
    for mine, found in zip(loaded.pins, seg.pins):
        assert np.allclose(mine.tip_mm, found.tip_mm) and np.allclose(mine.base_mm, found.base_mm)
        assert mine.diameter_mm == pytest.approx(found.diameter_mm)
        faces = loaded.faces[loaded.face_labels == mine.index]
        assert len(faces) and np.all(np.abs(loaded.vertices_mm[faces].mean(axis=1)[:, 0] - mine.tip_mm[0]) < 0.5)
    assert np.all(loaded.face_materials[loaded.face_labels > BODY] == METAL)
    assert np.all(loaded.vertices_mm[loaded.faces[loaded.face_labels > BODY]][:, :, 2] <= 1e-6)  # tails only


def test_step_solids_by_name_or_index(tmp_path):
    loaded = read_cad(DATA / "two_lead_component.step")
    instance, _, _ = cad_pin_labels(loaded.part)
    leads = sorted(set(loaded.part.face_groups[instance > 0].tolist()))
    by_name = tmp_path / "names.yaml"
    by_name.write_text(yaml.safe_dump({"solids": [loaded.group_names[g] for g in leads]}))
    by_index = tmp_path / "index.yaml"
    by_index.write_text(yaml.safe_dump({"solids": leads}))
    a = load_pins_file(by_name, loaded.part, solid_names=loaded.group_names)
    b = load_pins_file(by_index, loaded.part)
    assert len(a.pins) == 2 and np.array_equal(a.face_labels, b.face_labels)
    assert np.array_equal(a.face_labels, instance)  # the same pins as the training labels
    assert all(p.axis[2] < -0.99 for p in a.pins)


@pytest.mark.parametrize("text,expected", [
    ("pin: []\n", "unknown key"),
    ("pins:\n  - {base_mm: [0, 0, 0], tip_mm: [0, 0, -3]}\n", "pins[0].diameter_mm: missing required key"),
    ("pins:\n  - {base_mm: [0, 0, 0], tip_mm: [0, 0, -3], diameter_mm: -1}\n", "pins[0].diameter_mm: must be > 0"),
    ("pins:\n  - {base_mm: [0, 0, 0], tip_mm: [0, 0], diameter_mm: 1}\n", "pins[0].tip_mm: expected 3 numbers"),
    ("pins:\n  - {base_mm: [0, 0, 0], tip_mm: [0, 0, -300], diameter_mm: 1}\n", "pins[0].tip_mm"),
    ("pins:\n  - {base_mm: [0, 0, 0], tip_mm: [0, 0, 0], diameter_mm: 1}\n", "pins[0].tip_mm: equals base_mm"),
    ("solids: [0]\npins:\n  - {base_mm: [0, 0, 0], tip_mm: [0, 0, -3], diameter_mm: 1}\n", "either"),
    ("{}\n", "neither"),
    ("solids: [0]\n", "solids: header_1x4 has no solids"),
])
def test_bad_pins_files_are_one_line_errors_naming_the_key(tmp_path, capsys, text, expected):
    from setup_tools.cli import main

    path = tmp_path / "pins.yaml"
    path.write_text(text)
    header = export_mesh(make_part("header_1x4"), tmp_path / "header_1x4.stl")
    with pytest.raises(UserError, match=None) as error:
        load_pins_file(path, read_cad(header).part)
    assert expected in str(error.value) and "\n" not in str(error.value)
    assert main(["segment", str(header), "--pins", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert expected in err and len(err.splitlines()) == 1


def test_solid_names_that_do_not_exist(tmp_path):
    loaded = read_cad(DATA / "two_lead_component.step")
    path = tmp_path / "pins.yaml"
    path.write_text("solids: ['no such solid']\n")
    with pytest.raises(UserError, match=r"solids\[0\]: no solid named 'no such solid'"):
        load_pins_file(path, loaded.part, solid_names=loaded.group_names)
    path.write_text("solids: [99]\n")
    with pytest.raises(UserError, match=r"solids\[0\]: no solid 99"):
        load_pins_file(path, loaded.part)


def test_cli_segment_with_pins_skips_the_network_and_shows_them(tmp_path, capsys):
    from setup_tools.cli import main

    header = make_part("header_1x4")
    pins = write_pins(tmp_path / "pins.yaml", header.pins[:3])  # the fourth left out on purpose
    assert main(["segment", "header_1x4", "--pins", str(pins), "--out", str(tmp_path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["pin_count"] == 3 and report["model"].startswith("pins file")
    assert Path(report["png"]).stat().st_size > 0 and Path(report["ply"]).stat().st_size > 0
    assert main(["segment", "header_1x4", "--pins", str(pins), "--grasp", str(pins)]) == 2
    assert "leave out --grasp" in capsys.readouterr().err


def test_warnings_for_pin_sets_that_look_wrong():
    header = make_part("header_1x8")
    assert pin_warnings("h", header.pins) == []
    missing = [p for p in header.pins if p.index != 4]
    assert any("gap of 5.08 mm between pins 3 and 5" in w for w in pin_warnings("h", missing))
    long = [replace(p, tip_mm=p.tip_mm - [0, 0, 9.0]) if p.index == 2 else p for p in header.pins]
    assert any("pins 2 (12.00 mm) are not as long" in w for w in pin_warnings("h", long))
    split = header.pins + (replace(header.pins[0], index=9, base_mm=header.pins[0].base_mm + [0.3, 0, 0]),)
    assert any("one lead cut in two" in w for w in pin_warnings("h", split))
    wide = [replace(p, diameter_mm=3.0) if p.index == 5 else p for p in header.pins]
    messages = pin_warnings("h", wide)
    assert any("pin 5 is 3.00 mm wide" in w for w in messages) and any("not as thick" in w for w in messages)


def test_build_with_pins_uses_them_as_given_and_the_bundle_carries_them(tmp_path, capsys):
    """``build --pins`` on a CAD file: no network, the bundle's pins are the file's (a diameter the
    network would not have measured proves it)."""
    from service.bundle.archive import read_bundle
    from setup_tools.cli import main

    header = make_part("header_1x4")
    cad = export_mesh(header, tmp_path / "header.stl")
    given = [replace(p, diameter_mm=0.61) for p in header.pins]
    pins = write_pins(tmp_path / "pins.yaml", given)
    out = tmp_path / "h.pinb"
    assert main(["build", str(cad), "--pins", str(pins), "-o", str(out), "--hole-diameter", "1.2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert "segmentation" not in report["stages_s"] or report["stages_s"]["segmentation"] == 0
    manifest = read_bundle(out).manifest
    assert len(manifest["pins"]) == len(given)
    for p, g in zip(sorted(manifest["pins"], key=lambda p: p["base_mm"][0]), sorted(given, key=lambda p: p.base_mm[0])):
        assert p["diameter_mm"] == 0.61
        assert np.allclose(p["base_mm"], g.base_mm, atol=1e-6) and np.allclose(p["tip_mm"], g.tip_mm, atol=1e-6)
