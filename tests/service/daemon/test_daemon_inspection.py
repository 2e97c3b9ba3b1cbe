"""The daemon with the real inspection: a bundle from `pinspect-setup build`, a set from `pinspect-setup
simulate` replayed as the camera, the real ``service.vision.pipeline.Inspector`` from the default factory
(wrapped only to keep its results for the comparison with the truth), and the PLC handshake over
Modbus TCP.
"""

import asyncio
import json
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from daemon_support import port_of, running, write_config

from service.bundle.archive import read_bundle
from service.daemon.app import default_inspector_factory
from service.modbus.plc_sim import run_plc_sim
from service.vision.pipeline import Inspector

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
        assert cycle["dx_mm"] == pytest.approx(result.correction_dx_mm, abs=1e-5)  # float32 on the wire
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


@pytest.mark.wallclock
def test_each_replayed_cycle_answers_within_a_second(led, tmp_path):
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(led / "led5mm.pinb")}], "startup_recipe": 1,
                                  "camera": {"source": "replay", "path": str(led / "set"), "loop": False},
                                  "timeouts": {"grab_s": 2, "inspect_s": 5, "recipe_load_s": 60}}, frames=None)

    async def main():
        async with running(cfg) as d:
            return await run_plc_sim("127.0.0.1", port_of(d), cycles=FRAMES, timeout_s=10)

    out = asyncio.run(main())
    assert out["ok"] and max(c["trigger_to_valid_ms"] for c in out["cycles"]) < 1000, out


def _frames(led, *, bent: bool) -> list:
    truths = [json.loads(p.read_text()) for p in sorted((led / "set").glob("frame_*.json"))]
    return [led / "set" / f"frame_{t['index']:04d}.png" for t in truths if t["any_bent"] == bent]


def test_a_recipe_min_score_is_applied_to_the_match(led, tmp_path):
    """recipes[].min_score replaces the bundle's minimum: at 1.0 no real frame scores enough (PART_NOT_FOUND),
    the same frames with the bundle's own minimum are found."""
    straight = _frames(led, bent=False)[0]

    def cycles(min_score):
        recipe = {"number": 1, "bundle": str(led / "led5mm.pinb"), **({"min_score": min_score} if min_score else {})}
        (tmp_path / str(min_score)).mkdir()
        cfg = write_config(tmp_path / str(min_score), {
            "recipes": [recipe], "startup_recipe": 1, "camera": {"source": "folder", "path": str(straight)},
            "timeouts": {"grab_s": 2, "inspect_s": 10, "recipe_load_s": 60}}, frames=None)

        async def main():
            async with running(cfg) as d:
                return await run_plc_sim("127.0.0.1", port_of(d), cycles=1, timeout_s=20), d.recipe.bundle

        return asyncio.run(main())

    (strict, bundle), (own, _) = cycles(1.0), cycles(None)
    assert strict["cycles"][0]["code_name"] == "part_not_found" and strict["cycles"][0]["match_score"] < 1.0
    assert own["cycles"][0]["code_name"] == "accept"
    assert bundle.manifest["search"]["min_score"] < 1.0  # the bundle itself is unchanged
    (tmp_path / "bad").mkdir()
    with pytest.raises(Exception, match=r"recipes\[0\]\.min_score: must be a match score in \(0, 1\]"):
        write_config(tmp_path / "bad", {"recipes": [{"number": 1, "bundle": "x.pinb", "min_score": 1.5}]})


def test_pinspect_teach_on_the_running_daemon_and_offline_on_a_frame(led, tmp_path, capsys):
    """`pinspect teach` does what TEACH_REFERENCE does: through the running daemon's Modbus port (the part the
    camera sees now), or offline from a frame file into the state folder; a bent part never teaches."""
    from service.cli import main as cli

    straight, bent = _frames(led, bent=False)[0], _frames(led, bent=True)[0]
    doc = {"recipes": [{"number": 3, "bundle": str(led / "led5mm.pinb")}], "startup_recipe": 3,
           "camera": {"source": "folder", "path": str(straight)}, "timeouts": {"grab_s": 2, "inspect_s": 10, "recipe_load_s": 60}}
    tight = write_config(tmp_path, doc, frames=None, name="tight.yaml")  # teach.max_offset_*: 1 mm, 2 deg
    cfg = write_config(tmp_path, {**doc, "teach": {"max_offset_mm": 5, "max_offset_deg": 15}}, frames=None)
    teach_file = tmp_path / "state" / "teach" / "recipe-3.json"
    assert cli(["teach", "--config", tight["source"], "--frame", str(straight), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["error_name"] == "teach_out_of_range" and not teach_file.exists()  # the simulated part sits 2.5 mm off
    assert cli(["teach", "--config", cfg["source"], "--frame", str(bent), "--json"]) == 1
    refused = json.loads(capsys.readouterr().out)
    assert refused["ok"] is False and refused["error_name"] == "teach_failed" and not teach_file.exists()
    assert cli(["teach", "--config", cfg["source"], "--frame", str(straight), "--json"]) == 0
    offline = json.loads(capsys.readouterr().out)
    assert offline["ok"] and offline["path"] == str(teach_file)
    offline_pose = json.loads(teach_file.read_text())["g_T_obj"]
    teach_file.unlink()

    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--config", cfg["source"]],
                            stderr=subprocess.PIPE, text=True)
    try:
        status = tmp_path / "state" / "status.json"
        deadline = time.monotonic() + 60
        while not (status.exists() and json.loads(status.read_text()).get("active_recipe") == 3):
            assert time.monotonic() < deadline and proc.poll() is None, "daemon did not start"
            time.sleep(0.05)
        assert cli(["teach", "--config", cfg["source"], "--json"]) == 0
        online = json.loads(capsys.readouterr().out)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0, proc.stderr.read()
        proc.stderr.close()
    assert online["ok"] and online["mode"] == "daemon" and online["active_recipe"] == 3
    assert np.allclose(json.loads(teach_file.read_text())["g_T_obj"], offline_pose)  # the same frame, the same pose
