"""The integrator's loop on CAD through the CLI only: build a bundle from a mesh file whose name has spaces,
render a set exactly as the bundle labelled the part (``simulate --bundle``: its pins and grasp, bent pins
included), evaluate it; a set rendered another way is refused."""

import json
import shutil

import pytest

from service.bundle.archive import read_bundle
from setup_tools.cad.export import export_mesh
from setup_tools.cad.mesh import UNLABELLED
from setup_tools.cli import main
from setup_tools.parts import make_part


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from dataclasses import replace

    import numpy as np

    root = tmp_path_factory.mktemp("bundle_loop")
    part = make_part("led5mm")
    cad = export_mesh(replace(part, face_labels=np.full(len(part.faces), UNLABELLED), pins=()),
                      root / "my led (rev 2).stl")
    assert main(["build", str(cad), "-o", str(root / "b.pinb"), "--json"]) == 0
    return root, cad, read_bundle(root / "b.pinb")


def test_part_id_comes_from_any_file_name_and_a_bad_one_is_refused_before_the_build(built, tmp_path, capsys):
    root, cad, bundle = built
    assert bundle.manifest["part"]["id"] == "my_led_rev_2"
    capsys.readouterr()
    assert main(["build", str(cad), "-o", str(tmp_path / "x.pinb"), "--part-id", "my part"]) == 2
    err = capsys.readouterr().err
    assert "--part-id" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.pinb").exists()


def test_simulate_bundle_renders_its_pins_and_grasp_bent_or_straight_and_evaluate_accepts_it(built, capsys):
    root, cad, bundle = built
    out = root / "set"
    assert main(["simulate", str(cad), "--bundle", str(bundle.path), "--frames", "3", "--fast",
                 "--bent-fraction", "0.5", "--out", str(out), "--json"]) == 0
    rendered = json.loads((out / "set.json").read_text())
    assert rendered["grasp"]["g_T_obj"] == bundle.manifest["grasp"]["g_T_obj"]
    assert [p["tip_mm"] for p in rendered["pins"]] == [p["tip_mm"] for p in bundle.manifest["pins"]]
    capsys.readouterr()
    assert main(["evaluate", str(bundle.path), str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 3


def test_evaluate_refuses_a_set_of_another_grasp_or_other_pins(built, tmp_path, capsys):
    root, cad, bundle = built
    other = tmp_path / "other"
    assert main(["simulate", "led5mm", "--frames", "1", "--fast", "--out", str(other)]) == 0
    for change in ("grasp", "pins"):
        copy = tmp_path / change
        shutil.copytree(other, copy)
        meta = json.loads((copy / "set.json").read_text())
        meta["grasp"] = bundle.manifest["grasp"] if change == "pins" else meta["grasp"]
        meta["grasp"]["g_T_obj"][0][3] += 0.5 if change == "grasp" else 0.0
        meta["pins"] = meta["pins"][:1] if change == "pins" else bundle.manifest["pins"]
        (copy / "set.json").write_text(json.dumps(meta))
        capsys.readouterr()
        assert main(["evaluate", str(bundle.path), str(copy)]) == 2
        err = capsys.readouterr().err
        assert f"another {change}" in err or "other pins" in err
        assert "--bundle" in err and len(err.strip().splitlines()) == 1


def test_simulate_bundle_refuses_another_cad_file(built, tmp_path, capsys):
    root, cad, bundle = built
    other = export_mesh(make_part("header_1x4"), tmp_path / "other.stl")  # not the file the bundle was built from
    assert main(["simulate", str(other), "--bundle", str(bundle.path), "--out", str(tmp_path / "s")]) == 2
    assert "not the CAD file" in capsys.readouterr().err


def test_simulate_bundle_renders_from_the_bundles_pose_and_evaluate_refuses_another(built, tmp_path, capsys):
    """A bundle that inspects from another pose than the cell's first: its set is rendered from that pose
    (before, from the cell's first: a vendor crystal built at left30 was found in 0 of 20 frames), and a set
    from another pose is refused in one line."""
    root, cad, _ = built
    turned = tmp_path / "left30.pinb"
    assert main(["build", str(cad), "-o", str(turned), "--pose", "left30", "--json"]) == 0
    out = tmp_path / "set"
    assert main(["simulate", str(cad), "--bundle", str(turned), "--frames", "2", "--fast", "--out", str(out)]) == 0
    assert [v["name"] for v in json.loads((out / "set.json").read_text())["views"]] == ["left30"]
    capsys.readouterr()
    assert main(["evaluate", str(turned), str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["summary"]["found_rate"] == 1.0
    front = tmp_path / "front"
    assert main(["simulate", str(cad), "--bundle", str(turned), "--pose", "front", "--frames", "1", "--fast",
                 "--out", str(front)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(turned), str(front)]) == 2
    err = capsys.readouterr().err
    assert "pose front" in err and "left30" in err and len(err.strip().splitlines()) == 1
