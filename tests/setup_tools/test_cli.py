"""The command lines as a user runs them: real processes, exit codes, one-line errors, --json."""

import json

import numpy as np
import pytest
from command_line import assert_user_error, run

from setup_tools.cad.loading import read_cad
from setup_tools.cell.description import default_cell
from setup_tools.cell.grasp import default_grasp
from setup_tools.parts import make_part


def test_parts_list_json_names_every_family():
    p = run("parts", "list", "--json")
    assert p.returncode == 0, p.stderr
    rows = {r["name"]: r for r in json.loads(p.stdout)["parts"]}
    for name, pins in [("led5mm", 2), ("header_1x4", 4), ("header_2x5", 10), ("dsub9", 9), ("to220", 3), ("cap_radial", 2), ("dip8", 8)]:
        assert rows[name]["pins"] == pins


def test_parts_export_step_keeps_each_pin_a_solid(tmp_path):
    out = tmp_path / "dsub9.step"
    p = run("parts", "export", "dsub9", "-o", out, "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["pins"] == 9
    loaded = read_cad(out)
    assert sum(name.startswith("pin ") for name in loaded.group_names) == 9
    np.testing.assert_allclose(loaded.part.bounds_mm(), make_part("dsub9").bounds_mm(), atol=1e-3)


def test_simulate_json_summary_and_contact_sheet(tmp_path):
    p = run("simulate", "header_1x4", "--frames", 3, "--out", tmp_path / "s", "--noise", 2, "--bent-fraction", 1,
            "--contact-sheet", "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["ok"] and summary["frames"] == 3 and summary["part"] == "header_1x4"
    assert (tmp_path / "s" / "contact_sheet.png").is_file()
    assert len(list((tmp_path / "s").glob("frame_*.png"))) == 3 == len(list((tmp_path / "s").glob("frame_*.json")))


def test_simulate_a_cad_file_with_a_grasp_file(tmp_path):
    cad = tmp_path / "led.stl"
    assert run("parts", "export", "led5mm", "-o", cad).returncode == 0
    grasp = default_grasp(make_part("led5mm"), default_cell().gripper)
    gfile = tmp_path / "grasp.yaml"
    gfile.write_text("g_T_obj: " + json.dumps(grasp.g_T_obj.tolist()) + "\n")
    p = run("simulate", cad, "--grasp", gfile, "--frames", 2, "--out", tmp_path / "s", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["grasp"]["source"] == str(gfile)


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["simulate", "ledd", "--out", "{tmp}/s"], ["unknown part 'ledd'", "led5mm"]),
        (["simulate", "{tmp}/missing.step", "--out", "{tmp}/s"], ["missing.step"]),
        (["simulate", "led5mm", "--out", "{tmp}/s", "--cell", "{tmp}/cell.yaml"], ["cell.yaml:2", "camera.fx"]),
        (["simulate", "led5mm", "--out", "{tmp}/s", "--grasp", "{tmp}/far.yaml"], ["far.yaml", "part leaves the"]),
        (["simulate", "led5mm", "--out", "{tmp}/s", "--grasp", "{tmp}/bad.yaml"], ["bad.yaml", "g_T_obj"]),
        (["simulate", "led5mm", "--out", "{tmp}/s", "--bent-fraction", "2"], ["bent fraction"]),
        (["parts", "export", "led5mm", "-o", "{tmp}/x.iges"], ["x.iges"]),
    ],
)
def test_user_mistakes_are_one_line_errors(tmp_path, args, fragments):
    (tmp_path / "cell.yaml").write_text("camera:\n  fx: fast\n")
    g = default_grasp(make_part("led5mm"), default_cell().gripper).g_T_obj.copy()
    g[0, 3] += 80.0
    (tmp_path / "far.yaml").write_text("g_T_obj: " + json.dumps(g.tolist()) + "\n")
    (tmp_path / "bad.yaml").write_text("g_T_obj: [[1, 0], [0, 1]]\n")
    p = run(*[a.format(tmp=tmp_path) for a in args])
    assert_user_error(p, *fragments)
    assert not (tmp_path / "s").exists()


def test_device_cli_version():
    p = run("version", "--json", module="service.cli")
    assert p.returncode == 0 and json.loads(p.stdout)["version"]


def test_build_signed_then_inspect_bundle(tmp_path):
    key = tmp_path / "key"
    p = run("keygen", "-o", key, "--json")
    assert p.returncode == 0, p.stderr
    public = json.loads(p.stdout)["public_hex"]
    assert (key.stat().st_mode & 0o077) == 0 and (tmp_path / "key.pub").read_text().strip() == public
    out = tmp_path / "h.pinb"
    p = run("build", "header_1x4", "-o", out, "--hole-diameter", 1.2, "--sign-key", key, "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["ok"] and r["signed"] and r["version"] == 1 and r["inspection_pose"] == r["pose_selection"]["chosen"]
    assert set(r["stages_s"]) == {"load", "segmentation", "pose_selection", "templates", "finger_mask", "pin_models",
                                  "bundle_write", "total"}
    assert len(r["pose_selection"]["candidates"]) == 6 and (tmp_path / "h.poses.png").is_file()
    p = run("inspect-bundle", out, "--trusted-key", tmp_path / "key.pub", "--json")
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    assert info["signed"] and info["signed_by"] == public and info["preview"]
    assert all(pin["inspect"] for pin in info["pins"])


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["build", "header_1x4", "-o", "{tmp}/x.pinb", "--grasp", "{tmp}/grasp.txt"], ["grasp.txt", "unknown grasp file format"]),
        (["build", "{tmp}/block.stl", "-o", "{tmp}/x.pinb"], ["no pins found"]),
        (["build", "header_1x4", "-o", "{tmp}/x.pinb", "--hole-diameter", "0.5"], ["pin 1", "hole diameter"]),
        (["build", "header_1x4", "-o", "{tmp}/x.pinb", "--sign-key", "{tmp}/grasp.txt"], ["grasp.txt", "ed25519 private key"]),
    ],
)
def test_build_mistakes_are_one_line_errors_and_write_no_bundle(tmp_path, args, fragments):
    import trimesh

    (tmp_path / "grasp.txt").write_text("1 0 0 0\n")
    trimesh.creation.box(extents=(10.0, 6.0, 4.0)).export(tmp_path / "block.stl")
    assert_user_error(run(*[a.format(tmp=tmp_path) for a in args]), *fragments)
    assert not (tmp_path / "x.pinb").exists() and not list(tmp_path.glob(".*.tmp"))
