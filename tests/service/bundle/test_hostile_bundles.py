"""Bundles made by a careless integrator or an attacker, generated here with honest checksums: every one is
refused by `pinspect bundle verify` / `install` with one line (exit 2, no traceback), in bounded time and
memory, and none of them costs the part its last good version.

Covers issue 20: unsigned bundles with edited limits, huge arrays with correct sums, big / aliased / deep
manifests, broken newer versions against pruning, and temp files of killed installs.
"""

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from bundle_support import (
    HEIGHT,
    WIDTH,
    arrays,
    billion_laughs,
    command_peaks,
    make_bundle,
    manifest,
    members,
    points_member,
    repack,
    stream_zip,
    with_manifest,
    zip_members,
)
from daemon_support import ScriptedInspector, port_of, running, write_config

from service.bundle.archive import generate_key_pair, write_bundle
from service.bundle.contract import (
    MAX_ARRAY_BYTES,
    MAX_INFLATED_BYTES,
    MAX_MANIFEST_BYTES,
    MAX_MANIFEST_DEPTH,
    MAX_MANIFEST_NODES,
    MAX_PART_VERSION,
    MAX_TEMPLATE_POINTS,
    SYMBOL_LIMITS,
)
from service.bundle.store import store_for
from service.cli import main
from service.modbus.client import PlcClient
from service.modbus.plc_sim import run_plc_sim
from service.modbus.registers import ErrorCode

PEAK_RSS_MB = 300  # the budget for any bundle command on a hostile file
COMMAND_S = 10.0  # generous for a loaded 2-core machine; these commands take well under 2 s


def _config(tmp_path: Path, *, keys=(), allow_unsigned=False, keep=3, name="pinspect.yaml") -> Path:
    path = tmp_path / name
    doc = {"camera": {"source": "replay", "path": "frames"}, "state": {"dir": "state"},
           "bundles": {"trusted_keys": [k.hex() for k in keys], "allow_unsigned": allow_unsigned, "keep_versions": keep}}
    path.write_text(yaml.safe_dump(doc))
    return path


def _refused(capsys, *argv) -> str:
    """The one-line error of ``pinspect ARGV`` (exit 2, no traceback)."""
    code = main(list(argv))
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, (code, err)
    return err.strip()


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return make_bundle(tmp_path_factory.mktemp("good") / "good.pinb")


@pytest.fixture(scope="module")
def hostile(tmp_path_factory, good) -> dict:
    """name -> (file, the refusal's text): one of each kind the issue tried."""
    tmp = tmp_path_factory.mktemp("hostile")
    m = {n: d for n, d in members(good).items() if n != "SHA256SUMS"}
    real = yaml.safe_dump(manifest(), sort_keys=False)
    over_member = MAX_ARRAY_BYTES // 12 + 1  # (N, 3) float32 just over one member's cap
    under_member = MAX_ARRAY_BYTES // 12 - 1000  # three of these: each fits, together they do not
    out = {
        "one array over its cap": (
            stream_zip(tmp / "big-array.pinb", {n: d for n, d in m.items() if n != "arrays/tmpl_points_obj.npy"},
                        {"arrays/tmpl_points_obj.npy": points_member(over_member)}),
            f"member 'arrays/tmpl_points_obj.npy' is {12 * over_member + 128} bytes, over the {MAX_ARRAY_BYTES} limit"),
        "arrays adding up over the cap": (
            stream_zip(tmp / "big-total.pinb", {n: d for n, d in m.items() if "points" not in n and "tangents" not in n},
                        {f"arrays/{a}.npy": points_member(under_member)
                         for a in ("tmpl_points_obj", "tmpl_tangents_obj", "tmpl_far_points_obj")}),
            f"members add up to over {MAX_INFLATED_BYTES} bytes"),
        "manifest over its cap": (
            stream_zip(tmp / "big-manifest.pinb", {n: d for n, d in m.items() if n != "manifest.yaml"},
                        {"manifest.yaml": (real.encode() + b"#", MAX_MANIFEST_BYTES)}),
            f"member 'manifest.yaml' is {len(real) + 1 + MAX_MANIFEST_BYTES} bytes, over the {MAX_MANIFEST_BYTES} limit"),
        "billion laughs": (
            with_manifest(billion_laughs() + real, good, tmp, "laughs.pinb"),
            "manifest.yaml:1: YAML anchors and aliases are not allowed in a bundle"),
        "100,000 nested [": (  # libyaml's scanner gives up first ("while increasing flow level"): any one line
            with_manifest(real + "extra: " + "[" * 100_000 + "]" * 100_000 + "\n", good, tmp, "deep.pinb"),
            "deep.pinb: manifest.yaml"),
        "20 nested [": (
            with_manifest(real + "extra: " + "[" * 20 + "]" * 20 + "\n", good, tmp, "deep20.pinb"),
            f"nested deeper than {MAX_MANIFEST_DEPTH} levels"),
        "a million small nodes": (
            with_manifest(real.replace("inspection:\n", "inspection:\n  setup: [" + "0," * 1_000_000 + "0]\n"),
                            good, tmp, "nodes.pinb"),
            f"more than {MAX_MANIFEST_NODES} YAML nodes"),
        "a python tag": (
            with_manifest(real.replace("tool_version: test", "tool_version: !!python/object/apply:os.system [id]"),
                            good, tmp, "tag.pinb"),
            "manifest.yaml is not valid YAML: could not determine a constructor"),
        "part.version: true": (
            repack(good, tmp / "bool.pinb", manifest_doc={**manifest(), "part": {**manifest()["part"], "version": True}}),
            "part.version: expected a whole number, got True"),
        "part.version: 10**30": (
            repack(good, tmp / "huge-version.pinb", manifest_doc={**manifest(), "part": {**manifest()["part"], "version": 10**30}}),
            f"part.version: must be 1..{MAX_PART_VERSION}, got {10**30}"),
        "more model points than the cap": (
            repack(good, tmp / "points.pinb", set_arrays=_points(SYMBOL_LIMITS["N"] + 1, templates=16)),
            f"{SYMBOL_LIMITS['N'] + 1} model points, more than the {SYMBOL_LIMITS['N']} a bundle may hold"),
        "a template over its point cap": (
            repack(good, tmp / "template.pinb", set_arrays=_points(MAX_TEMPLATE_POINTS + 1)),
            f"a template of {MAX_TEMPLATE_POINTS + 1} model points, more than the {MAX_TEMPLATE_POINTS} one may hold"),
        "part id ../../etc": (
            repack(good, tmp / "etc.pinb", manifest_doc=manifest("../../etc")),
            "part.id: '../../etc' is not usable as a store name"),
        "a limit wider than the hole": (
            repack(good, tmp / "limit.pinb", manifest_doc={**manifest(), "pins": [
                {**p, "allowed_deviation_mm": 100.0} for p in manifest()["pins"]]}),
            "pins[0].allowed_deviation_mm: 100.0 mm is more than the hole clearance (hole - pin) / 2 = 0.2 mm"),
        "more templates than the cap": (
            repack(good, tmp / "templates.pinb", set_arrays={
                "tmpl_angles_deg": np.zeros(SYMBOL_LIMITS["T"] + 1),
                **{name: np.r_[np.zeros(SYMBOL_LIMITS["T"] + 1, np.int64), len(arrays()[name.replace("offsets", "index")])]
                   if name != "tmpl_offsets" else np.r_[np.zeros(SYMBOL_LIMITS["T"] + 1, np.int64), 6]
                   for name in arrays() if name.endswith("offsets")}}),
            f"{SYMBOL_LIMITS['T'] + 1} templates, more than the {SYMBOL_LIMITS['T']} a bundle may hold"),
    }
    return out


@pytest.mark.parametrize("kind", ["one array over its cap", "arrays adding up over the cap", "manifest over its cap",
                                  "billion laughs", "100,000 nested [", "20 nested [", "a million small nodes", "a python tag",
                                  "part.version: true", "part.version: 10**30", "part id ../../etc",
                                  "a limit wider than the hole", "more templates than the cap", "more model points than the cap",
                                  "a template over its point cap"])
def test_every_hostile_bundle_is_refused_in_one_line_by_verify_and_install(hostile, tmp_path, capsys, kind):
    path, message = hostile[kind]
    config = _config(tmp_path, allow_unsigned=True)  # the lab setting: the content checks alone must hold
    for command in ("verify", "install"):
        assert message in _refused(capsys, "bundle", command, str(path), "--config", str(config))
    assert not (tmp_path / "state" / "bundles").exists() or not list((tmp_path / "state" / "bundles").glob("*/*.pinb"))


def test_inspect_bundle_refuses_an_alias_bomb_in_one_line(hostile, capsys):
    from setup_tools.cli import main as setup_main

    path, message = hostile["billion laughs"]
    assert setup_main(["inspect-bundle", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def _points(n: int, templates: int = 1) -> dict:
    """``arrays()`` with ``n`` model points spread over the part's face (a ring of 8 mm), split into ``templates``
    equal templates 1 deg apart, and every search selection as large as the cap on rows allows."""
    a = arrays()
    ring = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a["tmpl_points_obj"] = np.stack([4 * np.cos(ring), 4 * np.sin(ring), np.zeros(n)], 1).astype(np.float32)
    a["tmpl_tangents_obj"] = np.stack([-np.sin(ring), np.cos(ring), np.zeros(n)], 1).astype(np.float32)
    a["tmpl_far_points_obj"], a["tmpl_flip_normals_obj"] = np.full((n, 3), np.nan, np.float32), np.zeros((n, 3), np.float32)
    a["tmpl_labels"], a["tmpl_refine"] = np.zeros(n, np.int16), np.ones(n, np.uint8)
    a["tmpl_angles_deg"] = np.arange(templates) - (templates - 1) / 2
    a["tmpl_offsets"] = np.linspace(0, n, templates + 1).astype(np.int64)
    rows = min(n, SYMBOL_LIMITS["M"])
    for name in a:
        if name.endswith("_index"):
            a[name] = np.linspace(0, n - 1, rows).astype(np.int64)
            a[name.replace("_index", "_offsets")] = np.linspace(0, rows, templates + 1).astype(np.int64)
    return a


def _at_caps(path: Path) -> Path:
    """The largest bundle the caps let through: N model points and every search selection at their caps, in
    the fewest templates that hold them (each template at its own cap)."""
    n = SYMBOL_LIMITS["N"]
    return write_bundle(path, manifest(), _points(n, templates=-(-n // MAX_TEMPLATE_POINTS)))


def test_bundle_commands_stay_within_300_mb_and_seconds_on_hostile_files(hostile, tmp_path):
    """The commands run one after another in a fresh process (as `pinspect` would, the same ``main``); its peak
    RSS (``resource.getrusage``) bounds every one of them."""
    config = _config(tmp_path, allow_unsigned=True)
    largest = _at_caps(tmp_path / "at-caps.pinb")
    runs = [["bundle", "verify", str(hostile[k][0]), "--config", str(config)]
            for k in ("one array over its cap", "arrays adding up over the cap", "manifest over its cap",
                      "billion laughs", "100,000 nested [", "a million small nodes")]
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.full((HEIGHT, WIDTH), 128, np.uint8))
    runs += [["bundle", "install", str(largest), "--config", str(config)], ["inspect", str(largest), str(frame)]]
    outs, peak_mb = command_peaks(runs)
    assert [o["rc"] for o in outs] == [2] * (len(runs) - 2) + [0, 0], outs
    assert all(o["s"] <= COMMAND_S for o in outs) and peak_mb <= PEAK_RSS_MB, (outs, peak_mb)
    assert store_for({"state": {"dir": str(tmp_path / "state")}, "bundles": {
        "trusted_keys": [], "keep_versions": 3, "allow_unsigned": True}}).versions("testpart") == [1]


def test_an_unsigned_bundle_with_edited_limits_is_refused_on_a_device_by_default(good, tmp_path, capsys):
    private, public = generate_key_pair()
    signed = make_bundle(tmp_path / "signed.pinb", signing_key=private)
    wider = {**manifest(), "pins": [{**p, "hole_diameter_mm": 200.5, "allowed_deviation_mm": 100.0} for p in manifest()["pins"]]}
    edited = repack(signed, tmp_path / "edited.pinb", manifest_doc=wider)  # sums recomputed, signature dropped
    resigned = zip_members(tmp_path / "kept-sig.pinb", {**members(edited), "SHA256SUMS.sig": members(signed)["SHA256SUMS.sig"]})
    device = _config(tmp_path, keys=[public])
    for path, message in ((edited, "bundle is not signed by a trusted key"), (resigned, "does not verify with any trusted key")):
        for command in ("verify", "install"):
            assert message in _refused(capsys, "bundle", command, str(path), "--config", str(device))
    fresh = _config(tmp_path, name="fresh.yaml")  # a device whose keys were never configured refuses every bundle, and says why
    for command in ("verify", "install"):
        assert "no trusted key is configured: bundles.trusted_keys, or bundles.allow_unsigned" in _refused(
            capsys, "bundle", command, str(edited), "--config", str(fresh))
    assert main(["bundle", "install", str(signed), "--config", str(device)]) == 0
    lab = _config(tmp_path, allow_unsigned=True, name="lab.yaml")  # the lab's explicit choice
    assert main(["bundle", "verify", str(edited), "--config", str(lab)]) == 0
    assert "valid, testpart v1, unsigned, accepted (bundles.allow_unsigned)" in capsys.readouterr().out
    bad = tmp_path / "yes.yaml"
    bad.write_text("camera: {source: replay, path: f}\nbundles:\n  allow_unsigned: yes please\n")
    assert f"{bad}:3: bundles.allow_unsigned: expected true or false" in _refused(capsys, "bundle", "list", "--config", str(bad))


def test_the_daemon_refuses_unsigned_bundles_unless_the_lab_allows_them_and_says_so(tmp_path, caplog):
    unsigned = make_bundle(tmp_path / "unsigned.pinb")
    recipes = {"recipes": [{"number": 1, "bundle": str(unsigned)}], "startup_recipe": 1}
    strict = write_config(tmp_path, {**recipes, "bundles": {"allow_unsigned": False}}, name="strict.yaml")
    lab = write_config(tmp_path, recipes, name="lab.yaml")

    async def loaded(cfg):
        async with running(cfg, inspector_factory=ScriptedInspector) as d:
            return d.recipe is not None

    assert not asyncio.run(loaded(strict))
    assert "every bundle will be refused as unsigned" in caplog.text and "not signed by a trusted key" in caplog.text
    caplog.clear()
    assert asyncio.run(loaded(lab))
    assert "bundles.allow_unsigned: true: bundles without a signature are accepted" in caplog.text


def _picky(bundle):
    """An inspector that cannot be set up from v2 on (a bundle that verifies but the device cannot run)."""
    if bundle.version > 1:
        raise ValueError(f"v{bundle.version}: templates do not fit this camera")
    return ScriptedInspector(bundle)


def test_broken_newer_versions_never_prune_the_last_good_one_and_a_restart_falls_back_to_it(tmp_path, capsys):
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "part": "testpart"}], "startup_recipe": 1,
                                  "bundles": {"keep_versions": 3}})
    store = store_for(cfg)
    store.install(make_bundle(tmp_path / "in" / "v1.pinb", version=1))

    async def serve(cycles=1):
        async with running(cfg, inspector_factory=_picky) as d:
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=cycles, clear_error=False)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                return d.recipe.bundle.version if d.recipe else None, out, (await plc.device_block())["ERROR_CODE"]

    assert asyncio.run(serve())[0] == 1  # v1 loads: the store records it as the part's last good version
    for v in (2, 3, 4):
        done = store.install(make_bundle(tmp_path / "in" / f"v{v}.pinb", version=v), activate=True)
    assert done["pruned"] == [2] and store.versions("testpart") == [1, 3, 4] and store.loaded_version("testpart") == 1
    version, out, error = asyncio.run(serve())  # a restart with the broken v4 active
    assert version == 1 and out["cycles"][0]["code_name"] == "accept" and error == ErrorCode.BUNDLE_INVALID
    assert "last version the daemon loaded" in _refused(capsys, "bundle", "remove", "testpart", "1", "--config", cfg["source"])
    assert main(["bundle", "list", "--json", "--config", cfg["source"]]) == 0
    (part,) = json.loads(capsys.readouterr().out)["parts"]
    assert part["active"] == 4 and part["loaded"] == 1


def test_a_killed_install_leaves_a_temp_file_that_the_next_store_operation_removes(tmp_path, capsys):
    config = _config(tmp_path, allow_unsigned=True)
    assert main(["bundle", "install", str(make_bundle(tmp_path / "v1.pinb", version=1)), "--config", str(config)]) == 0
    v2 = make_bundle(tmp_path / "v2.pinb", version=2)
    # a real install in its own process, killed (SIGKILL) after its copy is written, before the rename
    script = ("import os, signal, sys\nimport service.bundle.store as s\n"
              "s.BundleStore.read_copy = s.BundleStore.read\n"
              "def read(self, path):\n"
              "    if path.name.endswith('.tmp'): os.kill(os.getpid(), signal.SIGKILL)\n"
              "    return self.read_copy(path)\n"
              "s.BundleStore.read = read\nfrom service.cli import main\nmain(sys.argv[1:])\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run([sys.executable, "-c", script, "bundle", "install", str(v2), "--config", str(config)], env=env, timeout=120)
    assert done.returncode == -9
    part = tmp_path / "state" / "bundles" / "testpart"
    (left,) = part.glob(".*.tmp")
    assert left.name.startswith(".2.pinb.") and sorted(p.name for p in part.glob("*.pinb")) == ["1.pinb"]
    assert main(["bundle", "activate", "testpart", "1", "--config", str(config)]) == 0
    assert not list(part.glob(".*.tmp"))


def test_state_dir_keeps_the_config_s_bundle_settings(good, tmp_path, capsys):
    """Issue 29 case 8: ``--state-dir`` moves the store, not its rules: a lab's ``allow_unsigned`` still accepts,
    a device's trusted keys still refuse."""
    other = tmp_path / "other-state"
    lab = _config(tmp_path, allow_unsigned=True, name="lab.yaml")
    assert main(["bundle", "install", str(good), "--config", str(lab), "--state-dir", str(other)]) == 0
    assert "testpart v1: installed" in capsys.readouterr().out and (other / "bundles" / "testpart" / "1.pinb").exists()
    _, public = generate_key_pair()
    device = _config(tmp_path, keys=[public], keep=1, name="device.yaml")
    assert "bundle is not signed by a trusted key" in _refused(
        capsys, "bundle", "verify", str(good), "--config", str(device), "--state-dir", str(other))
