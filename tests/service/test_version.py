"""Issue 26 case 8: the version names the commit (bundles from different code can be told apart), the build
writes it into the bundle, and ``pinspect bundle list`` shows it per installed version."""

import json
import subprocess
from pathlib import Path

import yaml
from bundle_support import arrays, manifest

import service
from service._version import from_git
from service.bundle.archive import write_bundle
from service.cli import main

REPO = Path(__file__).parents[2]


def _git(root, *args):
    subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True)


def test_the_version_changes_with_every_commit_and_says_when_the_code_is_uncommitted(tmp_path):
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "one")
    (tmp_path / "service").mkdir()
    (tmp_path / "service" / "a.py").write_text("A = 1\n")
    first = from_git("0.2.0", tmp_path)
    _git(tmp_path, "add", "service")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "two")
    second = from_git("0.2.0", tmp_path)
    (tmp_path / "service" / "a.py").write_text("A = 2\n")
    assert first != second and second.startswith("0.2.0+g") and from_git("0.2.0", tmp_path) == second + ".dirty"
    assert from_git("0.2.0", tmp_path / "service" / "nowhere") is None


def test_this_checkout_reports_its_commit():
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short=10", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert service.__version__.startswith(f"{service.BASE_VERSION}+g{head}")


def test_bundle_list_shows_the_tool_version_of_each_installed_bundle(tmp_path, capsys):
    config = tmp_path / "pinspect.yaml"
    config.write_text(yaml.safe_dump({"camera": {"source": "replay", "path": "frames"}, "state": {"dir": "state"},
                                      "bundles": {"allow_unsigned": True}}))
    for version, tool in ((1, "0.2.0+g1111111111"), (2, "0.2.0+g2222222222")):
        bundle = write_bundle(tmp_path / f"testpart-{version}.pinb", {**manifest("testpart", version), "tool_version": tool}, arrays())
        assert main(["bundle", "install", str(bundle), "--config", str(config)]) == 0
    capsys.readouterr()
    assert main(["bundle", "list", "--config", str(config)]) == 0
    assert capsys.readouterr().out.strip() == "testpart: v1 (tool 0.2.0+g1111111111, active), v2 (tool 0.2.0+g2222222222)"
    assert main(["bundle", "list", "--json", "--config", str(config)]) == 0
    (part,) = json.loads(capsys.readouterr().out)["parts"]
    assert [v["tool_version"] for v in part["versions"]] == ["0.2.0+g1111111111", "0.2.0+g2222222222"]
