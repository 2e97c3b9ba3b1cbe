"""install.sh compiles the matcher's kernels into the unit's NUMBA_CACHE_DIR; staged with --destdir, the
cache must be found where the box runs the sources (numba names its folder after their absolute path)."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).parents[2]


def _kernels(sources: Path, cache: Path, *args, debug: bool = False) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(sources), "NUMBA_CACHE_DIR": str(cache)}
    if debug:
        env["NUMBA_DEBUG_CACHE"] = "1"
    return subprocess.run([sys.executable, "-m", "service.cli", "kernels", *args], capture_output=True, text=True,
                          timeout=300, env=env, cwd=sources)


def test_the_install_sh_cache_is_the_units():
    unit = (REPO / "deploy" / "pinspect.service").read_text()
    script = (REPO / "deploy" / "install.sh").read_text()
    (cache,) = re.findall(r"NUMBA_CACHE_DIR=(\S+)", unit)
    assert f"numba_cache={cache} " in script
    assert "kernels --compile" in script


def test_a_staged_cache_is_loaded_not_compiled_where_the_box_runs_it(tmp_path):
    pytest.importorskip("numba")
    box = tmp_path / "box" / "site"  # where the box runs the sources
    stage = tmp_path / "stage"  # the staging root: the same sources under stage/<box's path>
    staged = stage / box.relative_to("/")
    for where in (staged, box):
        shutil.copytree(REPO / "service", where / "service", ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "cache"
    out = _kernels(staged, cache, "--compile", "--staging-root", str(stage))
    assert out.returncode == 0 and "kernels compiled" in out.stdout, out.stderr
    out = _kernels(box, cache, "--compile", debug=True)
    assert out.returncode == 0 and "kernels compiled" in out.stdout, out.stderr
    assert "data loaded from" in out.stdout and "data saved to" not in out.stdout, out.stdout[-2000:]
    assert [p.name for p in cache.iterdir()] == [Path(out.stdout.split("data loaded from '")[1].split("'")[0]).parent.name]


def test_staging_root_needs_the_cache_dir_and_the_sources_under_it(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-m", "service.cli", "kernels", "--compile", "--staging-root", str(tmp_path)],
                         capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2
    assert out.stderr.strip() == "pinspect: error: --staging-root needs NUMBA_CACHE_DIR (the unit's cache folder, staged)"
