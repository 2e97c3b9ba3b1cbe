"""The matcher's compiled kernels (numba) against their numpy form: the same poses, scores and verdicts."""

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("numba")

from service.bundle.archive import read_bundle  # noqa: E402
from service.core.camera_model import CameraModel  # noqa: E402
from service.vision import kernels, kernels_numba  # noqa: E402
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
    inspector.model.refiner.kernels = form
    return inspector


def test_the_device_uses_the_compiled_kernels_once_warm(led):
    inspector = Inspector(led[0])
    assert kernels.wait_for_compiled(300)
    assert inspector.model.refiner.kernels is kernels_numba


def test_compiled_and_numpy_kernels_give_the_same_pose_and_verdicts(led):
    bundle, images = led
    compiled, reference = _inspector(bundle, kernels_numba), _inspector(bundle, kernels)
    codes = set()
    for image in images:
        a, b = compiled.inspect(image), reference.inspect(image)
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
        wa, wb = compiled.model.match(image, whole_pins=True), reference.model.match(image, whole_pins=True)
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
        assert kernels_numba.supports(camera.dist)
        fit = kernels_numba.fit_points(np.zeros(3), eye, eye, rows, points, tangents, nan, nan,
                                       np.zeros(50, bool), camera.K, camera.dist, (0, 0, 1920, 1080), finger, -np.inf,
                                       np.zeros(0), False)
        assert len(fit.keep) == 50
        np.testing.assert_allclose(fit.uv, camera.project(points), atol=1e-9)
    assert not kernels_numba.supports(np.r_[np.zeros(12), 0.01, 0.0])  # a tilted sensor: the numpy form


def test_warm_up_compiles_every_signature_an_inspection_uses(led):
    bundle, images = led
    kernels_numba.warm_up()
    compiled = [kernels_numba._fit_points, kernels_numba._edge_step, kernels_numba._edge_offsets,
                kernels_numba._coarse_totals, kernels_numba._shift_totals]
    before = [len(k.signatures) for k in compiled]
    inspector = Inspector(bundle)
    for image in images[:2]:
        inspector.inspect(image)
        inspector.model.match(image, whole_pins=True)
    assert [len(k.signatures) for k in compiled] == before


def test_in_view_is_the_kernels_test_of_the_window_and_fingers(led):
    model = Inspector(led[0]).model
    rows = np.arange(model.offsets[0], model.offsets[1])
    pose = np.array([0.4, -0.3, 0.02])
    uv = model.project(pose, model.model_points(rows, pose))
    for form in (kernels, kernels_numba):
        model.refiner.kernels = form
        fit = model.refiner.fit_points(rows, pose, margin=4.0)
        np.testing.assert_array_equal(np.flatnonzero(model.in_view(uv, 4.0)), fit.keep)


@pytest.mark.parametrize("module", [kernels, kernels_numba], ids=["numpy", "numba"])
def test_a_weak_edge_at_the_point_beats_a_stronger_one_across_the_lead(module):
    """A lead's outline at the point (contrast 30 grey) and its highlight 4.5 px inside (contrast 42): the
    point takes its own edge, not the strongest in the search (the old rule took the highlight).  Alone,
    the highlight is found, reading nearer than it lies: a far edge pulls the fit less."""
    offsets = kernels.profile_offsets(8.0)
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
    offsets = kernels.profile_offsets(4.0)
    prof = 80 + rng.normal(0, 3, (200, len(offsets)))
    for row, at, height in zip(prof, rng.uniform(-4, 4, 200), rng.uniform(-60, 60, 200)):
        row += height / (1 + np.exp(-(offsets - at) / 0.7))
    prof = cv2.GaussianBlur(prof.astype(np.float32), (0, 0), 0.8)
    want = kernels.edge_offsets(prof, offsets, 2.0, 2.0, 4.0)
    got = kernels_numba.edge_offsets(prof, offsets, 2.0, 2.0, 4.0)
    assert np.isfinite(want).sum() > 150
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], atol=1e-9)
