"""A real LED bundle and a simulated set of it, built once per session for the tests that need the
real inspector (the daemon's inspection, the overlay, the page)."""

import logging
import subprocess
import sys

import pytest
from flood_support import LogBytes

LED_FRAMES = 6  # frames of the simulated set, half of them with a lead bent 8-15 deg


def setup_cli(*args):
    out = subprocess.run([sys.executable, "-m", "setup_tools.cli", *args], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr


@pytest.fixture(scope="session")
def led(tmp_path_factory):
    """A folder with led5mm.pinb and set/ (frame_NNNN.png + its truth .json)."""
    root = tmp_path_factory.mktemp("led")
    setup_cli("build", "led5mm", "-o", str(root / "led5mm.pinb"))
    setup_cli(
        "simulate", "led5mm", "--frames", str(LED_FRAMES), "--out", str(root / "set"), "--seed", "3",
        "--bent-fraction", "0.5", "--bend-deg", "8:15", "--noise", "2", "--blur", "0.7",
    )
    return root


@pytest.fixture
def log_bytes():
    """What the daemon would write to its log during the test (the flood tests' bound)."""
    handler, root = LogBytes(), logging.getLogger()
    old = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    yield handler
    root.removeHandler(handler)
    root.setLevel(old)
