"""The daemon with the real inspection: a bundle from `pinspect-setup build`, a set from `pinspect-setup
simulate` replayed as the camera, the real ``service.vision.pipeline.Inspector`` from the default factory
(wrapped only to keep its results for the comparison with the truth), and the PLC handshake over
Modbus TCP. 
"""

import asyncio
import json

import numpy as np
import cv2
import pytest

from daemon_support import port_of, running, write_config
from service.daemon.app import default_inspector_factory
from service.bundle.archive import read_bundle
from service.vision.pipeline import Inspector
from service.modbus.plc_sim import run_plc_sim

FRAMES = 6  # the session's led set (fixture `led`, tests/service/conftest.py)


class _Recording:
    """The real Inspector, with every result it returned kept for the comparison with the truth."""

    def __init__(self, bundle):
        self.inner, self.results = default_inspector_factory(bundle), []

    def inspect(self, image, *, reference_g_T_obj=None):
        self.results.append(self.inner.inspect(image, reference_g_T_obj=reference_g_T_obj))
        return self.results[-1]


def test_replayed_set_through_the_handshake_matches_the_truth(led, tmp_path):
    cfg = write_config(
        tmp_path,
        {
            "recipes": [{"number": 1, "bundle": str(led / "led5mm.pinb")}],
            "startup_recipe": 1,
            "camera": {"source": "replay", "path": str(led / "set"), "loop": False},
            "timeouts": {"grab_s": 2, "inspect_s": 5, "recipe_load_s": 60},
        },
        frames=None,
    )
    made = []

    def factory(bundle):
        made.append(_Recording(bundle))
        return made[-1]

    async def main():
        async with running(cfg, inspector_factory=factory) as d:
            return await run_plc_sim("127.0.0.1", port_of(d), cycles=FRAMES, timeout_s=10)

    out = asyncio.run(main())
    assert out["ok"], out
    [inspector] = made
    direct = Inspector(read_bundle(led / "led5mm.pinb"))
    for i, (cycle, result) in enumerate(zip(out["cycles"], inspector.results, strict=True)):
        # the daemon's part: frame i reached the inspector unchanged and its result reached the PLC
        frame = cv2.imread(str(led / "set" / f"frame_{i:04d}.png"), cv2.IMREAD_UNCHANGED)
        assert direct.inspect(frame).code == result.code and cycle["result_code"] == int(result.code), i
        assert cycle["dx_mm"] == pytest.approx(result.dx_mm, abs=1e-5)  # float32 on the wire
        # the inspection's part: the verdict and the pose match the simulated truth
        truth = json.loads((led / "set" / f"frame_{i:04d}.json").read_text())
        # a part with a lead bent 8-15 deg and pushed deep into the fingers may not be localised at all:
        # then it is rejected as not found, which is still a reject
        allowed = ("accept", "pin_defect") + (("part_not_found",) if truth["any_bent"] else ())
        assert cycle["code_name"] in allowed, (i, result.message)
        assert cycle["accept"] == (not truth["any_bent"]), i
        # with a lead bent 8-15 deg the pose rests on the body alone; where the part also sits deep in
        # the fingers that is too little for 0.1 mm (a known limit, see the matcher's notes), so the
        # pose is held to the truth on the straight parts and the bent ones must be rejected
        if not truth["any_bent"]:
            measured = np.array(result.g_T_obj).reshape(4, 4)
            assert np.allclose(measured[:3, 3], np.array(truth["g_T_obj"])[:3, 3], atol=0.1), i
        assert cycle["trigger_to_valid_ms"] < 1000
