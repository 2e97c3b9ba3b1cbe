"""``pinspect-setup evaluate`` reads the manifest through the contract: a bundle ``bundle verify`` accepts
(here one without ``inspection.cutoffs``, which the contract allows) is evaluated, not a traceback."""

import json
import subprocess
import sys

from service.bundle.archive import read_bundle, write_bundle


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=600)


def test_evaluate_takes_a_bundle_without_cutoffs_that_verify_accepts(tmp_path):
    assert _run("setup_tools.cli", "build", "led5mm", "-o", str(tmp_path / "full.pinb")).returncode == 0
    assert _run("setup_tools.cli", "simulate", "led5mm", "--frames", "1", "--out", str(tmp_path / "set"), "--seed", "2").returncode == 0
    b = read_bundle(tmp_path / "full.pinb")
    manifest = {**b.manifest, "inspection": {k: v for k, v in b.manifest["inspection"].items() if k != "cutoffs"}}
    write_bundle(tmp_path / "bare.pinb", manifest, b.arrays, preview_png=b.preview_png)

    verify = _run("service.cli", "bundle", "verify", str(tmp_path / "bare.pinb"))
    assert verify.returncode == 0, verify.stdout + verify.stderr
    out = _run("setup_tools.cli", "evaluate", str(tmp_path / "bare.pinb"), str(tmp_path / "set"), "--json")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    assert json.loads(out.stdout)["frames"] == 1
