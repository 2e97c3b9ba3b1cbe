"""The search and the refiner on a bare part model: no MatchModel needed to find a part (service/vision/part_model.py)."""

import json

import cv2
import numpy as np

from service.bundle.archive import read_bundle
from service.core import transforms as T
from service.core.imaging import levels8
from service.vision.edges import smoothed
from service.vision.kernels import numpy_form
from service.vision.match_parameters import DEFAULT
from service.vision.part_model import PartModel
from service.vision.refine import Refiner
from service.vision.search import PyramidSearch, SearchFrame


def test_a_search_and_a_refiner_built_on_the_part_alone_find_the_part(led):
    bundle = read_bundle(led / "led5mm.pinb")
    part = PartModel(bundle.manifest, bundle.arrays)
    search, refiner = PyramidSearch(part, DEFAULT, numpy_form), Refiner(part, DEFAULT, numpy_form)
    u0, v0, u1, v1 = part.window
    straight = 0
    for tf in sorted((led / "set").glob("frame_*.json")):
        truth = json.loads(tf.read_text())
        if truth["any_bent"]:
            continue
        image = cv2.imread(str(tf.parent / truth["image"]), cv2.IMREAD_UNCHANGED)
        frame = SearchFrame(smoothed(levels8(image[v0:v1, u0:u1])))
        (_, start), *_ = search.mid(frame, search.coarse(frame, whole_pins=True), whole_pins=True)
        pose, _, n, _ = refiner.refine(frame.level0, start, whole_pins=True)
        s = truth["in_hand"]
        assert n >= DEFAULT.min_points and part.in_range(pose)
        assert np.hypot(pose[0] - s["dx_mm"], pose[1] - s["dy_mm"]) < 0.1, (truth["index"], pose, s)
        assert abs(np.degrees(pose[2]) - s["dtheta_deg"]) < 0.3, (truth["index"], pose, s)
        assert refiner.score(frame, pose) > 0.8
        straight += 1
    assert straight >= 2


def test_pose_of_inverts_g_T_obj(led):
    bundle = read_bundle(led / "led5mm.pinb")
    part = PartModel(bundle.manifest, bundle.arrays)
    for pose in [(0.0, 0.0, 0.0), (0.8, -1.2, np.radians(7.0)), (-2.0, 0.3, np.radians(-15.0))]:
        np.testing.assert_allclose(part.pose_of(part.g_T_obj(*pose)), pose, atol=1e-12)
        np.testing.assert_allclose(part.g_T_obj(*pose), T.in_hand_offset(*pose) @ part.g_T_nominal, atol=0)
