"""`pinspect inspect`: the device pipeline on image files, as a technician runs it."""

import json
import subprocess
import sys

import cv2
import numpy as np

from service.vision import overlay


def run(*args, module):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True, timeout=300)


def test_inspect_a_folder_of_frames(tmp_path):
    assert run("build", "header_1x4", "-o", tmp_path / "h.pinb", "--hole-diameter", "1.2", module="setup_tools.cli").returncode == 0
    sim = run("simulate", "header_1x4", "--frames", 3, "--out", tmp_path / "set", "--noise", 2, module="setup_tools.cli")
    assert sim.returncode == 0, sim.stderr
    p = run("inspect", tmp_path / "h.pinb", tmp_path / "set", "--overlay", tmp_path / "pictures", "--json", module="service.cli")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["images"] == 3 and out["accepted"] == 3  # straight pins: all accepted
    for r in out["results"]:  # what the device saw, one picture per image
        picture = cv2.imread(r["overlay"], cv2.IMREAD_COLOR)
        assert r["overlay"] == str(tmp_path / "pictures" / (r["image"].rsplit("/", 1)[1][:-4] + ".overlay.png"))
        assert picture.shape[1] == overlay.WIDTH_PX and np.all(picture == overlay.GREEN, axis=2).any()
    for r in out["results"]:
        truth = json.loads((tmp_path / "set" / r["image"].rsplit("/", 1)[1].replace(".png", ".json")).read_text())
        assert abs(r["g_T_obj"][3] - truth["g_T_obj"][0][3]) < 0.05


def test_inspect_bad_paths_are_one_line_errors(tmp_path):
    p = run("inspect", tmp_path / "missing.pinb", tmp_path, module="service.cli")
    assert p.returncode == 2 and "missing.pinb" in p.stderr and len(p.stderr.strip().splitlines()) == 1
