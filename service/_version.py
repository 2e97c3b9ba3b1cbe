"""The running code's version: stamped into a wheel at build time, else from the git checkout it runs from."""

from __future__ import annotations

import subprocess
from pathlib import Path

STAMP_MODULE = "_stamped_version"  # service/_stamped_version.py, written only into built wheels
_TREES = ("service", "setup_tools", "pyproject.toml")  # what can change a bundle


def current(base: str) -> str:
    """``base+g<commit>[.dirty]``; ``base+unknown`` outside a checkout and without a stamp."""
    try:
        from service._stamped_version import VERSION  # type: ignore[import-not-found]

        return VERSION
    except ImportError:
        return from_git(base, Path(__file__).resolve().parents[1]) or f"{base}+unknown"


def from_git(base: str, root: Path) -> str | None:
    """The version of the checkout at ``root`` (None when it is not one, or git is missing)."""
    def git(*args) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True,
                              timeout=10).stdout.strip()
    try:
        commit = git("rev-parse", "--short=10", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", *_TREES)
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{base}+g{commit}" + (".dirty" if dirty else "")
