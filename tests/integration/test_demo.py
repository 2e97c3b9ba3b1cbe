"""`make demo`'s flow, scaled down: bundles, a rendered run, the real daemon over Modbus TCP, plc-sim, insertion.

Two parts x 2 components (1 straight, 1 with a bent pin across the line of sight): every straight one
accepted and inserted within its holes' clearance, every bent one rejected, pictures written; the
DE-9 (interleaved pin rows, round pins lit coaxially) on its own; the two-view run (a pin bent along
the first camera's line of sight: caught with two views, missed by the first view alone).
"""

import json

from setup_tools.demo.insertion_demo import run_demo


def _check(report: dict, out) -> None:
    for c in report["components"]:
        where = f"{c['part']} #{c['number']} ({c['frame']}): {c['cycle']['code_name']}"
        if c["bent_pins"]:
            assert not c["cycle"]["accept"], where
            assert not c["insertion"]["fits"], where  # the bend is large enough to miss its hole
        else:
            assert c["cycle"]["accept"], where
            assert c["insertion"]["fits"], (where, c["insertion"])
        assert (out / c["overlay"]).is_file()
    assert report["ok"]
    assert (out / "index.html").is_file() and json.loads((out / "demo.json").read_text())["ok"]


def test_led_and_header_through_the_daemon_are_inserted_or_rejected_correctly(tmp_path):
    report = run_demo(tmp_path, parts=(("led5mm", 0.9), ("header_1x4", 1.2)), components=2, bent=1, show_progress=False)
    assert [r["components"] for r in report["rows"]] == [2, 2]
    _check(report, tmp_path)


def test_dsub_through_the_daemon_is_inserted_or_rejected_correctly(tmp_path):
    _check(run_demo(tmp_path, parts=(("dsub9", 1.1),), components=2, bent=1, show_progress=False), tmp_path)


def test_two_views_catch_bends_towards_the_first_camera_that_the_first_view_alone_misses(tmp_path):
    from setup_tools.demo.insertion_demo import format_views_table

    collected = []
    report = run_demo(tmp_path, views=2, components=2, bent=1, show_progress=False, collect=collected)
    for c in report["components"]:
        where = f"{c['part']} #{c['number']} ({c['frame']}): {c['cycle']['code_name']}"
        assert c["cycle"]["accept"] == (not c["bent_pins"]), where
        assert [v["view"] for v in c["cycle"]["views"]] == [0, 1] and c["cycle"]["views"][0]["view_done"], where
        if c["bent_pins"]:
            assert c["first_view_alone_accepts"], "the bend lies along the first view's line of sight"
        else:
            assert c["insertion"]["fits"], (where, c["insertion"])
        assert (tmp_path / c["overlay"]).is_file()
    (row,) = report["rows"]
    assert row["part"] == "led5mm" and row["bent_rejected"] == 1 and row["bent_rejected_first_view_alone"] == 0
    table = format_views_table(report)
    assert "led5mm      left30 + right60" in table and "bent rejected with two views: 1/1, by the first view alone: 0" in table
    assert report["ok"] and len(collected) == 2
