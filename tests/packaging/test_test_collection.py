"""Every test folder is collected: pytest skips folders matching ``norecursedirs`` (its default has "build",
which hid tests/setup_tools/build's 35 tests from every CI run until the project set its own list)."""

import ast
import fnmatch
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PYTEST_DEFAULT = ["*.egg", ".*", "_darcs", "build", "CVS", "dist", "node_modules", "venv", "{arch}"]


def test_no_test_folder_matches_a_pattern_pytest_does_not_recurse_into():
    found = re.search(r"^norecursedirs\s*=\s*(\[.*?\])", (ROOT / "pyproject.toml").read_text(), re.M)
    patterns = ast.literal_eval(found.group(1)) if found else PYTEST_DEFAULT
    folders = {p.parent for p in (ROOT / "tests").rglob("test_*.py")}
    hidden = sorted({str(f.relative_to(ROOT)) for f in folders for part in f.relative_to(ROOT / "tests").parts
                     if any(fnmatch.fnmatch(part, pattern) for pattern in patterns)})
    assert len(folders) > 10 and not hidden, hidden
