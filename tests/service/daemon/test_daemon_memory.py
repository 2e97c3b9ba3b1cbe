"""The daemon's memory with the compiled kernels and the largest bundle the caps allow (issue 29: <= 300 MB),
at its start and through recipe changes (each builds a new inspector).

The real `pinspect run` in its own process, with the unit's environment, numba's cache compiled beforehand
as the installer does (`pinspect kernels --compile`), the session's LED bundle scaled to the caps (each
template's rows three times over: 62,148 model points of the 65,536, 31,275 search rows of the 32,768) and
its replayed set; RSS and its peak read from /proc/PID/status after the kernels are loaded and cycles ran, and
again after three recipe changes between two recipes of that bundle.
"""

import asyncio
import gc
import importlib.util
import os
import re
import signal
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path

import numpy as np
import pytest
import yaml
from bundle_support import make_bundle
from daemon_support import ScriptedInspector, free_port, port_of, running, write_config

from service.bundle.archive import read_bundle, write_bundle
from service.bundle.contract import MAX_TEMPLATE_POINTS, SYMBOL_LIMITS
from service.daemon.memory import rss_kib
from service.modbus.client import PlcClient
from service.modbus.plc_sim import run_plc_sim
from service.modbus.registers import ErrorCode

BUDGET_BYTES = 300_000_000  # the "<= 300 MB RSS for the daemon": its RSS and its peak, start and recipe changes
UNIT = Path(__file__).resolve().parents[3] / "deploy" / "pinspect.service"
COPIES = 3  # the LED's rows this many times: the most that stays within every cap


def _scaled(src: Path, dst: Path, copies: int) -> Path:
    """``src`` with each template's rows repeated ``copies`` times (0.01 mm jitter on the points), every search
    selection naming all the copies of its rows."""
    b = read_bundle(src, require_signature=False)
    a, off = dict(b.arrays), b.arrays["tmpl_offsets"]
    sizes = np.diff(off)
    new_off = np.concatenate([[0], np.cumsum(copies * sizes)])
    order = np.concatenate([np.tile(np.arange(off[t], off[t + 1]), copies) for t in range(len(sizes))])
    out = {**a, "tmpl_offsets": new_off}
    for name in ("tmpl_points_obj", "tmpl_tangents_obj", "tmpl_far_points_obj", "tmpl_flip_normals_obj", "tmpl_labels",
                 "tmpl_refine"):
        out[name] = a[name][order]
    out["tmpl_points_obj"] += np.random.default_rng(0).normal(0, 0.01, out["tmpl_points_obj"].shape).astype(np.float32)
    for name in [n for n in a if n.endswith("_index")]:
        index, starts = a[name], a[name.replace("_index", "_offsets")]
        rows = [np.concatenate([new_off[t] + c * sizes[t] + index[starts[t]:starts[t + 1]] - off[t] for c in range(copies)])
                for t in range(len(sizes))]
        out[name] = np.concatenate(rows).astype(np.int64)
        out[name.replace("_index", "_offsets")] = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
    return write_bundle(dst, b.manifest, out)


def _unit_environment() -> dict:
    """The unit's ``Environment=`` (its cache folders left to the test's environment)."""
    (line,) = re.findall(r"^Environment=(.*)$", UNIT.read_text(), re.M)
    pairs = dict(item.split("=", 1) for item in line.split())
    return {k: v for k, v in pairs.items() if k not in ("XDG_CACHE_HOME", "NUMBA_CACHE_DIR")}


def test_the_daemon_with_compiled_kernels_and_the_largest_bundle_stays_within_300_mb(led, tmp_path):
    if importlib.util.find_spec("numba") is None:  # not imported here: LLVM's pages mapped in this process too stay in both
        pytest.skip("needs numba (the device extra)")
    bundle = _scaled(led / "led5mm.pinb", tmp_path / "at-caps.pinb", COPIES)
    a = read_bundle(bundle, require_signature=False).arrays
    n, widest = len(a["tmpl_points_obj"]), int(np.diff(a["tmpl_offsets"]).max())
    rows = max(len(v) for k, v in a.items() if k.endswith("_index"))
    assert SYMBOL_LIMITS["N"] * 0.9 < n <= SYMBOL_LIMITS["N"] and rows <= SYMBOL_LIMITS["M"] and widest <= MAX_TEMPLATE_POINTS
    env = {**{k: v for k, v in os.environ.items() if k not in ("JOURNAL_STREAM", "INVOCATION_ID")}, **_unit_environment(),
           "PYTHONPATH": os.pathsep.join(sys.path)}
    compiled = subprocess.run([sys.executable, "-m", "service.cli", "kernels", "--compile"], env=env, capture_output=True,
                              text=True, timeout=300)
    assert compiled.returncode == 0, compiled.stderr
    port = free_port()
    config = tmp_path / "pinspect.yaml"
    config.write_text(yaml.safe_dump({
        "modbus": {"host": "127.0.0.1", "port": port}, "web": {"port": free_port()}, "camera": {"source": "replay",
        "path": str(led / "set")}, "recipes": [{"number": 1, "bundle": str(bundle)}, {"number": 2, "bundle": str(bundle)}],
        "startup_recipe": 1, "state": {"dir": str(tmp_path / "state")}, "bundles": {"allow_unsigned": True},
        "timeouts": {"inspect_s": 10, "recipe_load_s": 60}}))
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--config", str(config)], env=env,
                            stderr=subprocess.PIPE, text=True)
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while not any("after the kernels loaded" in line for line in log):
            assert proc.poll() is None and time.monotonic() < deadline, "".join(log[-10:])
            time.sleep(0.1)
        out = asyncio.run(run_plc_sim("127.0.0.1", port, cycles=20, timeout_s=10))
        mem = rss_kib(proc.pid)
        # each change builds the recipe's inspector anew: main's code peaked at 294, 313, 334 MiB, RSS 264 MiB after
        changes = [asyncio.run(run_plc_sim("127.0.0.1", port, cycles=3, timeout_s=30, recipe=r)) for r in (2, 1, 2)]
        after = rss_kib(proc.pid)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
        reader.join(5)
        proc.stderr.close()
    assert out["ok"] and set(out["summary"]["codes"]) <= {"accept", "pin_defect"}, out["summary"]
    assert all(c["ok"] for c in changes), [c.get("error") for c in changes]
    assert any("kernels compiled" in line for line in log), "".join(log)
    print(f"\ndaemon with {n} model points, compiled kernels, after 20 cycles: RSS {mem['VmRSS'] / 1024:.0f} MiB "
          f"(anon {mem['RssAnon'] / 1024:.0f}, file {mem['RssFile'] / 1024:.0f}), peak {mem['VmHWM'] / 1024:.0f} MiB; "
          f"after three recipe changes RSS {after['VmRSS'] / 1024:.0f} MiB, peak {after['VmHWM'] / 1024:.0f} MiB = "
          f"{after['VmHWM'] * 1024 / 1e6:.0f} MB; {[line.split(': ', 1)[1].strip() for line in log if ' memory: ' in line]}")
    assert mem["VmRSS"] * 1024 <= BUDGET_BYTES and after["VmRSS"] * 1024 <= BUDGET_BYTES, (mem, after)
    # the peak, start-up and recipe changes in it: in a fresh venv (libraries just written by pip: large page-cache
    # folios on ext4 from Linux 6.16, ~50 MiB more of them mapped) it was 303-317 MB while the coarse plan's
    # rows x shifts array (~70 MiB) was one temporary, 275 MB since; main's code before this round: 349 MB
    assert after["VmHWM"] * 1024 <= BUDGET_BYTES, after


def test_a_recipe_change_builds_the_new_inspector_alone_and_a_failed_build_keeps_the_old_recipe_serving(tmp_path):
    """The serving inspector goes before the new one is built (two of the largest bundle side by side do not fit
    300 MB); a build that raises brings the serving one back (built again from its verified bundle), serving."""
    recipes = [{"number": n, "bundle": str(make_bundle(tmp_path / f"part{n}.pinb", part_id=f"part{n}"))} for n in (1, 2, 3)]
    cfg = write_config(tmp_path, {"recipes": recipes, "startup_recipe": 1})
    alive, beside = [], []  # the inspectors built, and how many were alive at each build

    def make(bundle):
        gc.collect()
        beside.append(sum(ref() is not None for ref in alive))
        if bundle.part_id == "part3":
            raise ValueError("no edges left after the finger mask")
        inspector = ScriptedInspector(bundle)
        alive.append(weakref.ref(inspector))
        return inspector

    async def main():
        async with running(cfg, inspector_factory=make) as d:
            port = port_of(d)
            changed = await run_plc_sim("127.0.0.1", port, cycles=1, recipe=2)
            failed = await run_plc_sim("127.0.0.1", port, cycles=1, recipe=3)
            async with PlcClient("127.0.0.1", port) as plc:
                return changed, failed, await plc.device_block(), d.recipe.inspector.bundle.part_id

    changed, failed, block, serving = asyncio.run(main())
    assert changed["ok"] and not failed["ok"] and failed["recipe_load"]["error_code"] == ErrorCode.INSPECTION_ERROR, failed
    assert beside == [0, 0, 0, 0], beside  # start, recipe 2, recipe 3 (raises), recipe 2 again: never two at once
    assert block["ACTIVE_RECIPE"] == 2 and serving == "part2" and failed["cycles"][0]["code_name"] == "accept"
