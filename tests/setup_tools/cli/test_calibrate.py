"""``pinspect-setup calibrate`` without an action: its own actions listed, not the top-level help."""

import subprocess
import sys


def test_calibrate_alone_lists_its_actions_and_fails():
    out = subprocess.run([sys.executable, "-m", "setup_tools.cli", "calibrate"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("usage: pinspect-setup calibrate") and "intrinsics" in out.stderr and "hand-eye" in out.stderr
    assert "COMMAND" not in out.stderr  # not the top-level help
    assert out.stderr.strip().splitlines()[-1] == "pinspect-setup: error: calibrate needs an ACTION: intrinsics or hand-eye"
