"""`pinspect bundle ...` and the bundle store: installs verified and atomic, bad bundles refused with the
store untouched, activate / rollback / remove / prune, remote install as command lines, and the daemon
taking an activation before its next trigger."""

import asyncio
import json
import stat
from pathlib import Path

import numpy as np
import pytest
import yaml
from bundle_support import make_bundle, manifest, members, npy, zip_members
from daemon_support import factory, port_of, running, write_config

import service.bundle.archive
import service.core.atomic_file
from service.bundle.archive import generate_key_pair
from service.bundle.contract import SCHEMA_VERSION
from service.bundle.store import BundleStore, remote_install, store_for
from service.cli import main
from service.modbus.plc_sim import run_plc_sim


def _config(tmp_path, keys=(), keep=3) -> Path:
    path = tmp_path / "pinspect.yaml"
    doc = {"camera": {"source": "replay", "path": "frames"}, "state": {"dir": "state"},
           "bundles": {"trusted_keys": [k.hex() for k in keys], "keep_versions": keep, "allow_unsigned": not keys}}
    path.write_text(yaml.safe_dump(doc))
    return path


def _cli(capsys, *argv, config):
    """Exit code and output of ``pinspect bundle ARGV --config CONFIG``."""
    code = main(["bundle", *argv, "--config", str(config)])
    out = capsys.readouterr()
    return code, out.out, out.err


def _refused(capsys, *argv, config) -> str:
    code, _, err = _cli(capsys, *argv, config=config)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("pinspect: error: ")
    return err.strip()


def _snapshot(root: Path) -> dict:
    """Every path under ``root`` with its bytes and mtime: 'nothing changed on disk' compares two of these."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*"))}


@pytest.fixture
def store_env(tmp_path):
    """A config, its store (installed: testpart v1, active) and a snapshot helper."""
    config = _config(tmp_path)
    v1 = make_bundle(tmp_path / "in" / "testpart-1.pinb", version=1)
    assert main(["bundle", "install", str(v1), "--config", str(config)]) == 0
    return config, tmp_path / "state" / "bundles"


def _bad_bundles(tmp_path: Path, good: Path) -> dict:
    m = members(good)
    big = npy(np.zeros(300_000))  # 2.4 MB of zeros: a few KB compressed, over the (lowered) member limit
    return {
        "truncated": (tmp_path / "trunc.pinb", lambda p: p.write_bytes(good.read_bytes()[: good.stat().st_size // 2]),
                      "not a readable bundle archive"),
        "traversal": (tmp_path / "trav.pinb", lambda p: zip_members(p, {**m, "../evil.npy": b"x"}), "unsafe member name '../evil.npy'"),
        "absolute": (tmp_path / "abs.pinb", lambda p: zip_members(p, {**m, "/etc/cron.d/x": b"x"}), "unsafe member name '/etc/cron.d/x'"),
        "symlink": (tmp_path / "link.pinb",
                    lambda p: zip_members(p, {**m, "preview.png": b"/etc/shadow"}, attrs={"preview.png": stat.S_IFLNK | 0o777}),
                    "not a regular file (links are refused)"),
        "bomb": (tmp_path / "bomb.pinb", lambda p: zip_members(p, {**m, "arrays/big.npy": big}), "over the 1048576 limit"),
        "schema": (tmp_path / "schema.pinb",
                   lambda p: zip_members(p, {**m, "manifest.yaml": yaml.safe_dump({**manifest(version=2), "schema_version": 99}).encode()}),
                   f"schema version 99, this software reads {SCHEMA_VERSION}"),
        "checksum": (tmp_path / "sum.pinb",
                     lambda p: zip_members(p, {**m, "manifest.yaml": yaml.safe_dump(manifest(version=7)).encode()}, sums=False),
                     "checksum mismatch for 'manifest.yaml'"),
        "incomplete": (tmp_path / "incomplete.pinb",
                       lambda p: zip_members(p, {n: d for n, d in m.items() if n != "arrays/tmpl_labels.npy"}),
                       "missing array 'tmpl_labels'"),
    }


@pytest.mark.parametrize("kind", ["truncated", "traversal", "absolute", "symlink", "bomb", "schema", "checksum", "incomplete"])
def test_a_bad_bundle_is_refused_by_install_and_verify_and_the_store_is_untouched(store_env, tmp_path, capsys, monkeypatch, kind):
    config, root = store_env
    monkeypatch.setattr(service.bundle.archive, "MAX_MEMBER_BYTES", 2**20)
    path, make, message = _bad_bundles(tmp_path, tmp_path / "in" / "testpart-1.pinb")[kind]
    make(path)
    before = _snapshot(root)
    assert message in _refused(capsys, "install", str(path), config=config)
    assert message in _refused(capsys, "install", str(path), "--activate", config=config)
    assert message in _refused(capsys, "verify", str(path), config=config)
    assert _snapshot(root) == before


def test_signatures_when_a_trusted_key_is_configured(tmp_path, capsys):
    private, public = generate_key_pair()
    other_private, other_public = generate_key_pair()
    config = _config(tmp_path, keys=[public])
    root = tmp_path / "state" / "bundles"
    unsigned = make_bundle(tmp_path / "unsigned.pinb")
    foreign = make_bundle(tmp_path / "foreign.pinb", signing_key=other_private)
    forged = zip_members(tmp_path / "forged.pinb", {**members(unsigned), "SHA256SUMS.sig": b"\0" * 64}, sums=False)
    for path, message in ((unsigned, "not signed by a trusted key"), (foreign, "does not verify with any trusted key"),
                          (forged, "does not verify with any trusted key")):
        assert message in _refused(capsys, "install", str(path), config=config)
        assert message in _refused(capsys, "verify", str(path), config=config)
        assert _snapshot(root) == {}
    signed = make_bundle(tmp_path / "signed.pinb", signing_key=private)
    code, out, _ = _cli(capsys, "verify", str(signed), "--json", config=config)
    assert code == 0 and json.loads(out)["signed_by"] == public.hex()
    code, out, _ = _cli(capsys, "install", str(signed), "--json", config=config)
    assert code == 0 and json.loads(out)["signed_by"] == public.hex()
    # a trusted key that is not one is a config error naming file:line: key
    config.write_text(config.read_text().replace(public.hex(), "abc"))
    assert "trusted_keys[0]: must be an ed25519 public key" in _refused(capsys, "list", config=config)


def test_install_list_activate_rollback_remove(store_env, tmp_path, capsys):
    config, root = store_env
    v2 = make_bundle(tmp_path / "in" / "testpart-2.pinb", version=2)
    code, out, _ = _cli(capsys, "install", str(v2), config=config)
    assert code == 0 and out.strip() == "testpart v2: installed, active v1"  # the first install activated v1
    assert (root / "testpart" / "active").read_text() == "1\n"
    code, out, _ = _cli(capsys, "install", str(v2), config=config)
    assert code == 0 and "already installed" in out
    other = make_bundle(tmp_path / "other.pinb", version=2, fill=1.0)
    assert "installed with other content" in _refused(capsys, "install", str(other), config=config)

    assert _cli(capsys, "activate", "testpart", "2", config=config)[0] == 0
    code, out, _ = _cli(capsys, "list", "--json", config=config)
    (part,) = json.loads(out)["parts"]
    assert part["part"] == "testpart" and part["active"] == 2 and [v["version"] for v in part["versions"]] == [1, 2]
    assert "is the active version" in _refused(capsys, "remove", "testpart", "2", config=config)
    assert "v3 is not installed (installed: v1, v2)" in _refused(capsys, "activate", "testpart", "3", config=config)

    code, out, _ = _cli(capsys, "rollback", "testpart", config=config)
    assert code == 0 and out.strip() == "testpart: rolled back to v1 (was v2)"
    assert "oldest installed version" in _refused(capsys, "rollback", "testpart", config=config)
    assert _cli(capsys, "remove", "testpart", "2", config=config)[0] == 0
    assert BundleStore(root).versions("testpart") == [1]
    assert "nothing is active" in _refused(capsys, "rollback", "nopart", config=config)
    assert not [p for p in root.rglob("*") if p.name.endswith(".tmp")]
    before = _snapshot(root)
    escape = zip_members(tmp_path / "escape.pinb", {**members(v2), "manifest.yaml": yaml.safe_dump(manifest("../x")).encode()})
    for command in ("install", "verify"):
        assert "part.id: '../x' is not usable as a store name" in _refused(capsys, command, str(escape), config=config)
    assert "nope.yaml: file not found" in _refused(capsys, "verify", str(v2), config=tmp_path / "nope.yaml")
    assert _snapshot(root) == before


def test_old_versions_beyond_keep_versions_are_pruned_but_never_the_active_one(tmp_path, capsys):
    config = _config(tmp_path, keep=2)
    for v in (1, 2, 3, 4):
        assert _cli(capsys, "install", str(make_bundle(tmp_path / f"t-{v}.pinb", version=v)), config=config)[0] == 0
    store = BundleStore(tmp_path / "state" / "bundles")
    assert store.active_version("testpart") == 1 and store.versions("testpart") == [1, 4]
    code, out, _ = _cli(capsys, "install", str(make_bundle(tmp_path / "t-5.pinb", version=5)), "--activate", "--json", config=config)
    assert code == 0 and json.loads(out)["pruned"] == [1] and store.versions("testpart") == [4, 5]


def test_a_crash_mid_install_leaves_no_half_bundle_and_the_active_version_unchanged(store_env, tmp_path, monkeypatch):
    config, root = store_env
    before = _snapshot(root)

    def power_cut(src, dst):
        raise KeyboardInterrupt  # the process dies between writing the copy and the rename

    monkeypatch.setattr(service.core.atomic_file.os, "replace", power_cut)
    with pytest.raises(KeyboardInterrupt):
        BundleStore(root).install(make_bundle(tmp_path / "in" / "testpart-2.pinb", version=2), activate=True)
    after = _snapshot(root)
    after.pop(".lock"), before.pop(".lock")  # the lock file is touched by every writer
    assert after == before and BundleStore(root).active_version("testpart") == 1


def test_remote_install_runs_scp_then_ssh_and_stops_at_the_first_failure(tmp_path):
    bundle = make_bundle(tmp_path / "testpart-1.pinb")
    ran = []

    class Done:
        def __init__(self, code):
            self.returncode = code

    commands = remote_install("pi@cell4", bundle, activate=True, runner=lambda argv: ran.append(argv) or Done(0))
    assert ran == commands and len(ran) == 2
    scp, ssh = ran
    assert scp[:3] == ["scp", "-q", "--"] and scp[3] == str(bundle) and scp[4].startswith("pi@cell4:/tmp/pinspect-upload-")
    remote = scp[4].split(":", 1)[1]
    assert ssh[:3] == ["ssh", "--", "pi@cell4"]
    assert ssh[3].startswith(f"pinspect bundle install --activate {remote}; ") and f"rm -f {remote}" in ssh[3]
    ran.clear()
    with pytest.raises(service.bundle.archive.UserError, match="scp to pi@cell4 failed"):
        remote_install("pi@cell4", bundle, runner=lambda argv: ran.append(argv) or Done(1))
    assert len(ran) == 1
    with pytest.raises(service.bundle.archive.BundleError, match="not a readable bundle"):  # a damaged file is not sent
        remote_install("pi@cell4", _config(tmp_path), runner=lambda argv: pytest.fail("ran"))


def test_the_daemon_takes_an_activation_before_the_next_trigger_and_keeps_serving_on_a_bad_one(tmp_path):
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "part": "testpart"}], "startup_recipe": 1})
    store = store_for(cfg)
    store.install(make_bundle(tmp_path / "in" / "testpart-1.pinb", version=1))
    store.install(make_bundle(tmp_path / "in" / "testpart-2.pinb", version=2))
    make = factory()

    async def main():
        async with running(cfg, inspector_factory=make) as d:
            assert d.recipe.bundle.version == 1
            store.activate("testpart", 2)
            await run_plc_sim("127.0.0.1", port_of(d), cycles=1)
            taken = d.recipe.bundle.version
            # an activation whose file went bad after it was activated: the old version keeps serving
            path = store.bundle_path("testpart", 1)
            store.activate("testpart", 1)
            path.write_bytes(path.read_bytes()[:100])
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=1)
            return taken, d.recipe.bundle.version, out

    taken, kept, out = asyncio.run(main())
    assert taken == 2 and kept == 2 and out["ok"] and out["cycles"][0]["code_name"] == "accept"
    assert [m.bundle.version for m in make.made] == [1, 2]


def test_a_recipe_names_a_bundle_or_a_part_not_both(tmp_path):
    with pytest.raises(service.bundle.archive.UserError, match=r"recipes\[0\]: give exactly one of bundle"):
        write_config(tmp_path, {"recipes": [{"number": 1, "part": "a", "bundle": "a.pinb"}]})
    with pytest.raises(service.bundle.archive.UserError, match=r"recipes\[0\].part: part id '../x' is not usable"):
        write_config(tmp_path, {"recipes": [{"number": 1, "part": "../x"}]})


def test_with_a_trusted_key_the_daemon_loads_no_unsigned_bundle(tmp_path):
    private, public = generate_key_pair()
    signed = make_bundle(tmp_path / "signed.pinb", signing_key=private)
    unsigned = make_bundle(tmp_path / "unsigned.pinb")
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(unsigned)}, {"number": 2, "bundle": str(signed)}],
                                  "startup_recipe": 1, "bundles": {"trusted_keys": [public.hex()], "allow_unsigned": False}})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            refused = d.recipe
            load = await run_plc_sim("127.0.0.1", port_of(d), cycles=1, recipe=2)
            return refused, load, d.recipe.bundle.signed_by

    refused, load, signed_by = asyncio.run(main())
    assert refused is None and load["recipe_load"]["loaded"] and signed_by == public.hex()
