"""The command lines as a user runs them: a real process, and the check of a one-line user error (exit 2)."""

import subprocess
import sys


def run(*args, module="setup_tools.cli"):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True, timeout=120)


def assert_user_error(p, *fragments):
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    for f in fragments:
        assert f in lines[0], lines[0]
