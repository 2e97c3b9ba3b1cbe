"""The matcher's compiled kernels (numba) against their numpy form: the same poses, scores and verdicts."""

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest

pytest.importorskip("numba")

from service.bundle.archive import read_bundle  # noqa: E402
from service.core.camera_model import CameraModel  # noqa: E402
from service.vision import kernels  # noqa: E402
from service.vision.kernels import compiled, numpy_form  # noqa: E402
from service.vision.pipeline import Inspector  # noqa: E402
from setup_tools.build.bundle_builder import build_bundle  # noqa: E402
from setup_tools.cell.description import default_cell  # noqa: E402
from setup_tools.cell.grasp import default_grasp  # noqa: E402
from setup_tools.parts import make_part  # noqa: E402
from setup_tools.sim.sensor import DisturbanceRange  # noqa: E402
from setup_tools.sim.simulate import BendRange, SimulationSpec, simulate_set  # noqa: E402

CELL = default_cell()
NOISY = DisturbanceRange(noise_sigma=3.0, blur_sigma_px=1.0, exposure=0.3)


@pytest.fixture(scope="module")
def led(tmp_path_factory):
    """An LED bundle (long leads: the whole-pin refit runs on every frame) and noisy frames, half with a
    bent lead."""
    root = tmp_path_factory.mktemp("led")
    part = make_part("led5mm")
    grasp = default_grasp(part, CELL.gripper)
    build_bundle(part, CELL, grasp, root / "b.pinb", hole_diameter_mm=0.9)
    spec = SimulationSpec(frames=8, seed=31, disturbances=NOISY, bends=BendRange(fraction=0.5, angle_deg=(4.0, 12.0)))
    simulate_set(part, CELL, grasp, spec, root / "set", show_progress=False)
    images = [cv2.imread(str(root / "set" / json.loads(t.read_text())["image"]), cv2.IMREAD_UNCHANGED)
              for t in sorted((root / "set").glob("frame_*.json"))]
    return read_bundle(root / "b.pinb"), images


def _inspector(bundle, form):
    inspector = Inspector(bundle)
    inspector.model.use_kernels(form)
    return inspector


def test_the_device_uses_the_compiled_kernels_once_warm(led):
    inspector = Inspector(led[0])
    assert kernels.wait_for_compiled(300)
    assert inspector.model.refiner.kernels is compiled and inspector.model.search.kernels is compiled
    assert kernels.status() == {"form": "compiled", "state": "ready", "error": None}


def test_compiled_and_numpy_kernels_give_the_same_pose_and_verdicts(led):
    bundle, images = led
    fast, reference = _inspector(bundle, compiled), _inspector(bundle, numpy_form)
    codes = set()
    for image in images:
        a, b = fast.inspect(image), reference.inspect(image)
        assert a.code == b.code
        codes.add(a.code.name)
        assert [p.ok for p in a.pins] == [p.ok for p in b.pins]
        assert bool(a.g_T_obj) == bool(b.g_T_obj)
        if a.g_T_obj:  # found: the pose in the grasp frame
            np.testing.assert_allclose(np.reshape(a.g_T_obj, (4, 4))[:3, 3], np.reshape(b.g_T_obj, (4, 4))[:3, 3], atol=1e-6)
        np.testing.assert_allclose((a.correction_dx_mm, a.correction_dy_mm), (b.correction_dx_mm, b.correction_dy_mm), atol=1e-6)
        assert abs(a.correction_dtheta_deg - b.correction_dtheta_deg) < 1e-6
        assert abs(a.match_score - b.match_score) < 1e-9
        # the whole-pin search directly (the second opinion's path)
        wa, wb = fast.model.match(image, whole_pins=True), reference.model.match(image, whole_pins=True)
        np.testing.assert_allclose((wa.dx_mm, wa.dy_mm), (wb.dx_mm, wb.dy_mm), atol=1e-6)
    assert {"ACCEPT", "PIN_DEFECT"} <= codes  # both kinds of frame were compared


def test_compiled_projection_is_opencvs_camera_model():
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-20, 20, 50), rng.uniform(-15, 15, 50), rng.uniform(120, 180, 50)])
    eye = np.eye(4)
    rows = np.arange(50)
    tangents = np.tile([1.0, 0.0, 0.0], (50, 1))
    nan = np.full((50, 3), np.nan)
    finger = np.full((1080, 1920), 100.0, np.float32)
    for dist in ([], [0.15, -0.05, 0.001, -0.002, 0.01], [-0.1, 0.02, 0.0, 0.001, 0.0, 0.05, -0.01, 0.002, 1e-3, -2e-3, 5e-4, 1e-4]):
        camera = CameraModel(K=CameraModel.default().K, dist=np.asarray(dist, dtype=np.float64), width=1920, height=1080)
        assert compiled.supports(camera.dist)
        fit = compiled.fit_points(np.zeros(3), eye, eye, rows, points, tangents, nan, nan,
                                  np.zeros(50, bool), camera.K, camera.dist, (0, 0, 1920, 1080), finger, -np.inf,
                                  np.zeros(0), False)
        assert len(fit.keep) == 50
        np.testing.assert_allclose(fit.uv, camera.project(points), atol=1e-9)
    assert not compiled.supports(np.r_[np.zeros(12), 0.01, 0.0])  # a tilted sensor: the numpy form


def test_warm_up_compiles_every_signature_an_inspection_uses(led):
    bundle, images = led
    compiled.warm_up()
    jitted = [compiled._fit_points, compiled._edge_step, compiled._edge_offsets,
              compiled._coarse_totals, compiled._shift_totals]
    before = [len(k.signatures) for k in jitted]
    inspector = Inspector(bundle)
    for image in images[:2]:
        inspector.inspect(image)
        inspector.model.match(image, whole_pins=True)
    assert [len(k.signatures) for k in jitted] == before


def test_in_view_is_the_kernels_test_of_the_window_and_fingers(led):
    model = Inspector(led[0]).model
    rows = np.arange(model.offsets[0], model.offsets[1])
    pose = np.array([0.4, -0.3, 0.02])
    uv = model.project(pose, model.model_points(rows, pose))
    for form in (numpy_form, compiled):
        model.use_kernels(form)
        fit = model.refiner.fit_points(rows, pose, margin=4.0)
        np.testing.assert_array_equal(np.flatnonzero(model.in_view(uv, 4.0)), fit.keep)


@pytest.mark.parametrize("module", [numpy_form, compiled], ids=["numpy", "numba"])
def test_a_weak_edge_at_the_point_beats_a_stronger_one_across_the_lead(module):
    """A lead's outline at the point (contrast 30 grey) and its highlight 4.5 px inside (contrast 42): the
    point takes its own edge, not the strongest in the search (the old rule took the highlight).  Alone,
    the highlight is found, reading nearer than it lies: a far edge pulls the fit less."""
    offsets = numpy_form.profile_offsets(8.0)
    step = lambda at, height: height / (1 + np.exp(-(offsets - at) / 0.7))  # noqa: E731 - a blurred step
    both = (60 + step(0.0, 30.0) + step(4.5, 42.0)).astype(np.float32)[None]
    highlight_only = (60 + step(4.5, 42.0)).astype(np.float32)[None]
    jac = np.ones((1, 3))
    at_point, alone = (-module.edge_step(prof, offsets, jac, 2.0, 2.0, 4.0, 4.685, 0.5, 1).r[0]
                       for prof in (both, highlight_only))
    assert at_point == pytest.approx(0.0, abs=0.1)
    assert 3.5 < alone < 4.5



def test_compiled_edge_offsets_are_the_numpy_ones():
    """The joint pose of several views takes each point's edge from ``edge_offsets``: the compiled form
    finds the same edges (random profiles: edges of both polarities, noise, none at all)."""
    rng = np.random.default_rng(7)
    offsets = numpy_form.profile_offsets(4.0)
    prof = 80 + rng.normal(0, 3, (200, len(offsets)))
    for row, at, height in zip(prof, rng.uniform(-4, 4, 200), rng.uniform(-60, 60, 200)):
        row += height / (1 + np.exp(-(offsets - at) / 0.7))
    prof = cv2.GaussianBlur(prof.astype(np.float32), (0, 0), 0.8)
    want = numpy_form.edge_offsets(prof, offsets, 2.0, 2.0, 4.0)
    got = compiled.edge_offsets(prof, offsets, 2.0, 2.0, 4.0)
    assert np.isfinite(want).sum() > 150
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], atol=1e-9)


def _status_in_a_fresh_process(code: str) -> list:
    out = subprocess.run([sys.executable, "-c", "import json\nfrom service.vision import kernels\n" + code],
                         capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr
    return [json.loads(line) for line in out.stdout.splitlines()]


def test_status_says_which_form_serves_before_during_and_after_the_warm_up():
    before, during, after = _status_in_a_fresh_process(
        "print(json.dumps(kernels.status()))\nkernels.start_warm_up()\nprint(json.dumps(kernels.status()))\n"
        "kernels.wait_for_compiled(600)\nprint(json.dumps(kernels.status()))")
    assert before == {"form": "numpy", "state": "unavailable", "error": "not started"}
    assert during == {"form": "numpy", "state": "compiling", "error": None}
    assert after == {"form": "compiled", "state": "ready", "error": None}


def test_status_without_numba_is_unavailable_and_the_numpy_form_serves():
    (got,) = _status_in_a_fresh_process(
        "import sys\nsys.modules['numba'] = None\nassert not kernels.wait_for_compiled(60)\n"
        "assert kernels.current(kernels.numpy_form.np.zeros(5)) is kernels.numpy_form\nprint(json.dumps(kernels.status()))")
    assert got["form"] == "numpy" and got["state"] == "unavailable" and "numba" in got["error"]


def test_compiled_projection_of_two_cameras_in_two_threads_is_each_cameras_own():
    """Two inspection threads with different cameras: nothing of one camera's distortion leaks into the other's."""
    rng = np.random.default_rng(5)
    points = np.column_stack([rng.uniform(-20, 20, 40), rng.uniform(-15, 15, 40), rng.uniform(120, 180, 40)])
    cameras = [CameraModel(K=CameraModel.default().K, dist=np.asarray(d, dtype=np.float64), width=1920, height=1080)
               for d in ([0.15, -0.05, 0.001, -0.002, 0.01], [-0.2, 0.08, 0.0, 0.003, 0.0])]
    finger = np.full((1080, 1920), 100.0, np.float32)
    eye, rows = np.eye(4), np.arange(40)
    tangents, nan = np.tile([1.0, 0.0, 0.0], (40, 1)), np.full((40, 3), np.nan)
    compiled.warm_up()

    def run(camera):
        want = camera.project(points)
        for _ in range(300):
            fit = compiled.fit_points(np.zeros(3), eye, eye, rows, points, tangents, nan, nan, np.zeros(40, bool),
                                      camera.K, camera.dist, (0, 0, 1920, 1080), finger, -np.inf, np.zeros(0), False)
            np.testing.assert_allclose(fit.uv, want, atol=1e-9)

    with ThreadPoolExecutor(2) as pool:
        for f in [pool.submit(run, c) for c in cameras]:
            f.result()
