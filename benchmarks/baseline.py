"""Same-run comparisons against an earlier commit (``--baseline REV`` of the speed benchmarks).

The machine is shared and its speed drifts, so a figure is only worth its comparison with another
taken beside it: the earlier commit is checked out into a temporary git worktree and run from there
(``PYTHONPATH`` wins over the editable install), and the two codes take turns, A B A B, each run in
a fresh process pinned to the given cores (``taskset -c``).  Ratios are taken pair by pair.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def worktree(rev: str):
    """A temporary detached git worktree of ``rev`` (removed afterwards); yields its path."""
    tmp = Path(tempfile.mkdtemp(prefix="pinspect-baseline-"))
    tree = tmp / "tree"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--quiet", str(tree), rev], check=True)
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a kill still removes the worktree
    try:
        yield tree
    finally:
        signal.signal(signal.SIGTERM, previous)
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False)
        with contextlib.suppress(OSError):
            tmp.rmdir()


def run_json(tree: Path, args: list[str], cpus: str, timeout_s: float = 3600) -> dict:
    """Run ``python ARGS`` (absolute paths) with ``tree`` first on PYTHONPATH, pinned to ``cpus``; its last
    stdout line as JSON."""
    if not (tree / "service").is_dir():  # else Python skips the path and imports the editable install's code
        raise RuntimeError(f"{tree}: no service package there (worktree removed?)")
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(["taskset", "-c", cpus, sys.executable, *args], env=env, capture_output=True, text=True,
                         timeout=timeout_s)
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {' '.join(args[:2])} failed ({out.returncode}): {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def commit_of(tree: Path) -> str:
    """Short commit of a tree, ``+changes`` when its tracked files differ from it."""
    head = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return head + ("+changes" if dirty else "")


def run_inspector(tree: Path, mode: str, bundle: Path, set_dir: Path, cpus: str, *extra: str) -> dict:
    """``benchmarks/run_inspector.py MODE`` of this tree's benchmarks, run on ``tree``'s code."""
    script = REPO / "benchmarks" / "run_inspector.py"
    return run_json(tree, [str(script), mode, str(Path(bundle).resolve()), str(Path(set_dir).resolve()), *extra], cpus)


def pair_ratio(a: list[float], b: list[float]) -> float:
    """Median of the per-pair ratios a / b (runs taken in turn)."""
    return float(np.median(np.asarray(a) / np.asarray(b)))
