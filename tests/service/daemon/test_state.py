"""The state folder: teach references per recipe, atomic files, the rejected-frame cap, the summary."""

import json
import os

import numpy as np
import pytest

from service.daemon.state import StateDir, atomic_write


def test_teach_reference_round_trip_and_part_check(tmp_path):
    s = StateDir(tmp_path)
    s.prepare()
    m = np.eye(4)
    m[:3, 3] = [0.25, -1.5, 0.0]
    path = s.save_teach_reference(3, m.ravel(), part_id="led5mm", part_version=2)
    assert path == tmp_path / "teach" / "recipe-3.json"
    assert np.array_equal(StateDir(tmp_path).teach_reference(3, part_id="led5mm"), m)
    assert s.teach_reference(3, part_id="dsub9") is None  # taught for another part
    assert s.teach_reference(4, part_id="led5mm") is None
    assert list(tmp_path.rglob("*.tmp")) == []


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path, monkeypatch):
    target = tmp_path / "status.json"
    target.write_text("old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError):
        atomic_write(target, b"new", durable=True)
    assert target.read_text() == "old" and list(tmp_path.glob(".*.tmp")) == []


def test_prepare_removes_temp_files_left_by_a_crash(tmp_path):
    (tmp_path / "teach").mkdir()
    (tmp_path / ".status.json.abc.tmp").write_text("x")
    (tmp_path / "teach" / ".recipe-1.json.abc.tmp").write_text("x")
    StateDir(tmp_path).prepare()
    assert list(tmp_path.rglob("*.tmp")) == []


def test_rejected_frames_capped_by_count_and_size(tmp_path):
    s = StateDir(tmp_path, keep_rejected=True, max_files=4, max_mb=1.0)
    s.prepare()
    rng = np.random.default_rng(0)
    noisy = rng.integers(0, 255, (400, 400), dtype=np.uint8)  # ~160 kB as PNG: noise does not compress
    paths = [s.keep_rejected(noisy, result_id=i, code_name="pin_defect") for i in range(8)]
    left = sorted((tmp_path / "rejected").glob("*.png"))
    assert left == paths[-4:] and s.last_rejected() == paths[-1]
    small = StateDir(tmp_path, keep_rejected=True, max_files=100, max_mb=0.35)
    small.keep_rejected(noisy, result_id=9, code_name="pin_defect")
    left = sorted((tmp_path / "rejected").glob("*.png"))
    assert sum(p.stat().st_size for p in left) <= 0.35 * 2**20 and left[-1].name.endswith("-r00009-pin_defect.png")
    assert StateDir(tmp_path, keep_rejected=False).keep_rejected(noisy, result_id=10, code_name="x") is None  # disabled


def test_rejected_16_bit_frames_stay_16_bit(tmp_path):
    import cv2

    s = StateDir(tmp_path, keep_rejected=True)
    s.prepare()
    frame = np.full((5, 6), 50000, np.uint16)
    path = s.keep_rejected(frame, result_id=1, code_name="part_not_found")
    assert np.array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), frame)


def test_summary_of_a_fresh_and_a_used_folder(tmp_path):
    assert StateDir(tmp_path / "none").summary()["daemon"] is None
    s = StateDir(tmp_path)
    s.prepare()
    s.save_status({"running": True, "pid": 2**22 + 12345, "active_recipe": 1})
    s.save_last_result({"result_id": 4, "code_name": "accept"})
    s.save_teach_reference(1, np.eye(4), part_id="p", part_version=1)
    summary = s.summary()
    assert summary["daemon"]["running"] is False  # that pid does not exist
    assert summary["last_result"]["result_id"] == 4
    assert summary["teach_references"]["1"]["part_id"] == "p"
    assert summary["last_rejected_image"] is None
    json.dumps(summary)


def test_a_kept_reject_is_frame_overlay_and_result_pruned_together(tmp_path):
    s = StateDir(tmp_path, max_files=2)  # kept by default
    s.prepare()
    frame = np.full((30, 40), 7, np.uint8)
    paths = [s.keep_rejected(frame, result_id=i, code_name="pin_defect", overlay=b"\xff\xd8jpeg%d" % i,
                             result={"result_id": i, "code_name": "pin_defect"}) for i in range(1, 4)]
    left = sorted(p.name for p in (tmp_path / "rejected").iterdir())
    stems = [p.name[: -len(".png")] for p in paths[1:]]
    assert left == sorted(f"{st}{ext}" for st in stems for ext in (".json", ".overlay.jpg", ".png"))  # the oldest trio gone
    listed = s.rejected(10)
    assert [r["result"]["result_id"] for r in listed] == [3, 2] and listed[0]["image"] == paths[2].name
    assert listed[0]["result"]["image"] == paths[2].name and listed[0]["overlay"] == f"{stems[1]}.overlay.jpg"
    assert s.rejected_file(listed[0]["overlay"]).read_bytes() == b"\xff\xd8jpeg3"
    for bad in ("../status.json", "status.json", ".hidden.png", "x/y.png", paths[0].name):
        assert s.rejected_file(bad) is None
