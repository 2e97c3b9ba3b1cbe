"""The daemon with the real inspection: a bundle from `pinspect-setup build`, a set from `pinspect-setup
simulate` replayed as the camera, the default inspector factory (``service.pipeline.Inspector``), and
the PLC handshake over Modbus TCP.  Skipped only while ``service/pipeline.py`` does not exist.
"""

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import service

if not (Path(service.__file__).parent / "pipeline.py").exists():  # only then; a broken import must fail
    pytest.skip("service/pipeline.py does not exist yet", allow_module_level=True)

from daemon_support import port_of, running, wait_until, write_config  # noqa: E402
from service.plc_sim import run_plc_sim  # noqa: E402

FRAMES = 6


def _setup(*args):
    out = subprocess.run([sys.executable, "-m", "setup_tools.cli", *args], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr


@pytest.fixture(scope="module")
def led(tmp_path_factory):
    root = tmp_path_factory.mktemp("led")
    _setup("build", "led5mm", "-o", str(root / "led5mm.pinb"))
    _setup(
        "simulate", "led5mm", "--frames", str(FRAMES), "--out", str(root / "set"), "--seed", "3",
        "--bent-fraction", "0.5", "--bend-deg", "8:15", "--noise", "2", "--blur", "0.7",
    )
    return root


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
    last = tmp_path / "state" / "last_result.json"

    async def main():
        cycles, results = [], []
        async with running(cfg) as d:  # the default inspector factory: service.pipeline.Inspector
            for i in range(FRAMES):
                out = await run_plc_sim("127.0.0.1", port_of(d), cycles=1, timeout_s=10)
                assert out["ok"], out
                cycles.append(out["cycles"][0])
                await wait_until(lambda: last.exists() and json.loads(last.read_text())["result_id"] == i + 1)
                results.append(json.loads(last.read_text()))
        return cycles, results

    cycles, results = asyncio.run(main())
    for i, (cycle, result) in enumerate(zip(cycles, results)):
        truth = json.loads((led / "set" / f"frame_{i:04d}.json").read_text())
        assert cycle["code_name"] in ("accept", "pin_defect"), (i, result["message"])
        assert cycle["accept"] == (not truth["any_bent"]), i
        measured = np.array(result["g_T_obj"]).reshape(4, 4)
        assert np.allclose(measured[:3, 3], np.array(truth["g_T_obj"])[:3, 3], atol=0.1), i
        assert cycle["trigger_to_valid_ms"] < 1000
