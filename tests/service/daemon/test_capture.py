"""Capture through the real daemon: ``pinspect capture`` asks it (state folder), plc-sim triggers over Modbus,
and the frames land in DIR exactly as grabbed, named as commission and the replay camera read them, with the
bundle and each trigger's result beside them; a bad folder or a full disk is one line and never a failed cycle."""

import asyncio
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from bundle_support import make_bundle, two_view_arrays, two_view_manifest
from daemon_support import factory, port_of, running, two_camera_config, views_factory, wait_until, write_config

from service.bundle.archive import write_bundle
from service.cameras.images import view_groups
from service.cli import main
from service.modbus.plc_sim import run_plc_sim


def _frames16(folder, values):
    """frame_NNNN.png as 16-bit frames (80x60), a gradient plus the value: a capture must keep every bit."""
    folder.mkdir(parents=True)
    frames = []
    for i, v in enumerate(values):
        f = (np.arange(60 * 80, dtype=np.uint16).reshape(60, 80) * 7 + v).astype(np.uint16)
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), f)
        frames.append(f)
    return frames


def _cfg(tmp_path, extra=None, frames=(10, 20, 30)):
    bundle = make_bundle(tmp_path / "p.pinb")
    return write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1, **(extra or {})},
                        frames=frames)


async def _cli(capsys, *argv) -> tuple[int, str, str]:
    """``pinspect ARGV`` beside the in-process daemon, once it has written its first status.json (the CLI reads it)."""
    status = Path(argv[argv.index("--config") + 1]).parent / "state" / "status.json"
    await wait_until(status.exists)
    rc = await asyncio.to_thread(main, list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_capture_saves_the_next_n_triggers_as_grabbed(tmp_path, capsys):
    grabbed = _frames16(tmp_path / "frames16", (100, 200, 300))
    cfg = _cfg(tmp_path, {"camera": {"source": "replay", "path": "frames16"}}, frames=None)
    out_dir = tmp_path / "capture"

    async def run():
        async with running(cfg, inspector_factory=factory()) as d:
            asked = await _cli(capsys, "capture", "--frames", "2", str(out_dir), "--config", cfg["source"], "--json")
            plc = await run_plc_sim("127.0.0.1", port_of(d), cycles=3)
            state_file = tmp_path / "state" / "capture.json"  # written by the capture's thread after it ends
            await wait_until(lambda: json.loads(state_file.read_text())["state"] == "done")
            status = await _cli(capsys, "status", "--config", cfg["source"])
            return asked, plc, status

    (rc, text, _), plc, (status_rc, status, _) = asyncio.run(run())
    assert rc == 0 and json.loads(text)["state"] == "capturing" and json.loads(text)["frames_wanted"] == 2
    assert plc["ok"] and len(plc["cycles"]) == 3  # answered as usual (pin_defect: the scripted inspector's bright frames)
    assert sorted(p.name for p in out_dir.iterdir()) == ["capture.json", "frame_0000.png", "frame_0001.png"]
    for i in (0, 1):
        saved = cv2.imread(str(out_dir / f"frame_{i:04d}.png"), cv2.IMREAD_UNCHANGED)
        assert saved.dtype == np.uint16 and np.array_equal(saved, grabbed[i])
    doc = json.loads((out_dir / "capture.json").read_text())
    assert doc["state"] == "done" and doc["bundle"]["part"] == "testpart" and doc["bundle"]["version"] == 1
    assert len(doc["bundle"]["sha256"]) == 64
    assert [(t["name"], t["files"], t["result_id"], t["code_name"]) for t in doc["triggers"]] == [
        (f"frame_000{i}", [f"frame_000{i}.png"], i + 1, plc["cycles"][i]["code_name"]) for i in (0, 1)]
    # the registers carry float32
    assert [t["correction_dx_mm"] for t in doc["triggers"]] == [pytest.approx(c["dx_mm"], abs=1e-4) for c in plc["cycles"][:2]]
    assert status_rc == 0 and f"capture done: 2 of 2 frames in {out_dir}" in status


def test_a_part_of_two_views_is_name_and_name_view1(tmp_path):
    """One camera, two views per part: each part's views are one name, as commission groups them."""
    bundle = write_bundle(tmp_path / "two.pinb", two_view_manifest(), two_view_arrays())
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1},
                       frames=(10, 20, 30, 40))

    async def run():
        async with running(cfg, inspector_factory=views_factory()) as d:
            await d.start_capture(tmp_path / "cap", 2, source="test")
            plc = await run_plc_sim("127.0.0.1", port_of(d), cycles=2)
            await wait_until(lambda: d.capture.doc()["state"] == "done")
            return plc

    assert asyncio.run(run())["ok"]
    groups = view_groups(sorted((tmp_path / "cap").glob("*.png")), 2)
    values = [[int(cv2.imread(str(f), cv2.IMREAD_UNCHANGED).mean()) for f in g] for g in groups]
    assert [[f.name for f in g] for g in groups] == [["frame_0000.png", "frame_0000.view1.png"],
                                                     ["frame_0001.png", "frame_0001.view1.png"]]
    assert values == [[10, 20], [30, 40]]


def test_two_cameras_at_one_trigger_give_both_views(tmp_path):
    cfg = two_camera_config(tmp_path)

    async def run():
        async with running(cfg, inspector_factory=views_factory()) as d:
            await d.start_capture(tmp_path / "cap", 1, source="test")
            await run_plc_sim("127.0.0.1", port_of(d), cycles=2)
            await wait_until(lambda: d.capture.doc()["state"] == "done")

    asyncio.run(run())
    files = sorted(p.name for p in (tmp_path / "cap").glob("*.png"))
    assert files == ["frame_0000.png", "frame_0000.view1.png"]
    assert [int(cv2.imread(str(tmp_path / "cap" / f)).mean()) for f in files] == [10, 70]


def test_a_bad_folder_or_a_stopped_daemon_is_one_line(tmp_path, capsys):
    cfg = _cfg(tmp_path)
    (tmp_path / "a-file").write_text("")
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "frame_0000.png").write_bytes(b"")

    async def run():
        async with running(cfg, inspector_factory=factory()) as d:
            bad = await _cli(capsys, "capture", "--frames", "3", str(tmp_path / "a-file" / "cap"), "--config", cfg["source"])
            used = await _cli(capsys, "capture", "--frames", "3", str(tmp_path / "used"), "--config", cfg["source"])
            d.capture.min_free_bytes = 2**62  # a disk with less free than a capture leaves: "full"
            full = await _cli(capsys, "capture", "--frames", "3", str(tmp_path / "cap"), "--config", cfg["source"], "--json")
            d.capture.min_free_bytes = 0
            too_many = await _cli(capsys, "capture", "--frames", "501", str(tmp_path / "cap"), "--config", cfg["source"])
            plc = await run_plc_sim("127.0.0.1", port_of(d), cycles=1)
            return bad, used, full, too_many, plc, d.capture.doc()

    bad, used, full, too_many, plc, doc = asyncio.run(run())
    for rc, _, err in (bad, used, too_many):
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert bad[2].strip() == f"pinspect: error: {tmp_path / 'a-file' / 'cap'}: not a writable folder (Not a directory)"
    assert used[2].strip().endswith("holds frames already (frame_*.png); capture into an empty folder")
    assert too_many[2].strip().endswith("--frames: must be 1..500, got 501")
    assert full[0] == 2 and json.loads(full[1])["error"].startswith(f"{tmp_path / 'cap'}: disk full (")
    assert plc["cycles"][0]["code_name"] == "accept" and doc["state"] == "idle"  # nothing armed by a refusal
    # the daemon stopped: said at once, nothing left behind for a later daemon to take
    rc, _, err = asyncio.run(_cli(capsys, "capture", "--frames", "3", str(tmp_path / "cap"), "--config", cfg["source"]))
    assert rc == 2 and err.strip() == (f"pinspect: error: the daemon is not running (state folder {tmp_path / 'state'}): "
                                       "a capture saves the frames it grabs")
    assert not (tmp_path / "state" / "capture_request.json").exists()


@pytest.mark.parametrize("limit", ["disk", "cap"])
def test_a_disk_filling_up_ends_the_capture_never_the_cycle(tmp_path, limit):
    cfg = _cfg(tmp_path)

    async def run():
        async with running(cfg, inspector_factory=factory()) as d:
            await d.start_capture(tmp_path / "cap", 3, source="test")
            if limit == "disk":
                d.capture.min_free_bytes = 2**62
            else:
                d.capture.max_bytes = 1  # the first frame already passes it
            plc = await run_plc_sim("127.0.0.1", port_of(d), cycles=3)
            await wait_until(lambda: d.capture.doc()["state"] == "failed")
            return plc, d.capture.doc()

    plc, doc = asyncio.run(run())
    assert plc["ok"] and [c["code_name"] for c in plc["cycles"]] == ["accept"] * 3
    expected = "disk full (" if limit == "disk" else "the capture reached its 0 MB cap"
    assert doc["frames_saved"] == 0 and doc["error"].startswith(f"{tmp_path / 'cap'}: {expected}")
    assert doc["error"].endswith("after 0 of 3 frames")
    assert json.loads((tmp_path / "state" / "capture.json").read_text())["error"] == doc["error"]
    assert not list((tmp_path / "cap").glob("*.png"))
