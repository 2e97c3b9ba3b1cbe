"""Parts of several views through the real Modbus server: plc-sim and an independent raw master drive
VIEW -> TRIGGER -> VIEW_DONE (the robot may move) -> ... -> the final view's RESULT_VALID carrying the
combined result and TILT_DEG; a view out of order or missing is VIEW_MISSING (ERROR_CODE VIEW_SEQUENCE),
never an accept.  Inspection is scripted (``daemon_support.ScriptedViews``); the two-view bundle and
everything else is the production path."""

import asyncio
import struct

import pytest
from bundle_support import two_view_arrays, two_view_manifest
from daemon_support import port_of, running, two_camera_config, views_factory, write_config
from modbus_support import RawModbusTcp

from service.bundle.archive import write_bundle
from service.modbus.client import PlcClient
from service.modbus.plc_sim import run_plc_sim
from service.modbus.registers import ErrorCode, Status
from service.vision.result import ResultCode


def _cfg(tmp_path, frames):
    bundle = write_bundle(tmp_path / "two.pinb", two_view_manifest(), two_view_arrays())
    return write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1}, frames=frames)


def _plc_sim(cfg, make, **kwargs) -> dict:
    """plc-sim against the daemon of ``cfg`` with the inspectors ``make`` makes."""
    async def main():
        async with running(cfg, inspector_factory=make) as d:
            return await run_plc_sim("127.0.0.1", port_of(d), **kwargs)

    return asyncio.run(main())


def test_two_views_per_part_through_plc_sim(tmp_path):
    cfg = _cfg(tmp_path, (10, 20, 30, 40))  # part 1: views 10, 20; part 2: views 30, 40
    make = views_factory()
    out = _plc_sim(cfg, make, cycles=2)
    assert out["ok"], out
    assert out["views_expected"] == 2
    first, second = out["cycles"]
    assert [(v["view"], v["view_done"], v["view_echo"]) for v in first["views"]] == [(0, True, 0), (1, False, 1)]
    assert first["accept"] and first["dx_mm"] == pytest.approx(0.15) and first["tilt_deg"] == pytest.approx(0.2)
    assert second["dx_mm"] == pytest.approx(0.35) and second["tilt_deg"] == pytest.approx(0.4)
    assert [c["result_id"] for c in out["cycles"]] == [1, 2]  # one result per part, not per view
    assert make.made[-1].calls == [(0, 10.0), (1, 20.0), (0, 30.0), (1, 40.0)]


@pytest.mark.parametrize("order, measured", [([1], []), ([0, 0], [(0, 10.0)])])
def test_a_view_out_of_order_or_missing_rejects_the_part_with_its_code(tmp_path, order, measured):
    cfg = _cfg(tmp_path, (10, 20, 30, 40))
    make = views_factory()

    async def main():
        async with running(cfg, inspector_factory=make) as d:
            wrong = await run_plc_sim("127.0.0.1", port_of(d), cycles=1, view_order=order)
            again = await run_plc_sim("127.0.0.1", port_of(d), cycles=1, clear_error=False)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                block = await plc.device_block()
            return wrong, again, block

    wrong, again, block = asyncio.run(main())
    part = wrong["cycles"][0]
    assert part["result_code"] == ResultCode.VIEW_MISSING and not part["accept"]
    assert part["error_code"] == ErrorCode.VIEW_SEQUENCE
    assert make.made[-1].calls[:len(measured)] == measured
    # the next part starts again at view 0 and is inspected as usual (ERROR stays latched until CLEAR_ERROR)
    assert again["cycles"][0]["result_code"] == ResultCode.ACCEPT and again["cycles"][0]["views"][0]["view_done"]
    assert block["ERROR_CODE"] == ErrorCode.VIEW_SEQUENCE and Status(block["STATUS"]) & Status.ERROR


def test_a_view_the_inspector_cannot_use_ends_the_part_at_once(tmp_path):
    out = _plc_sim(_cfg(tmp_path, (0, 20, 30, 40)), views_factory(), cycles=1)
    part = out["cycles"][0]
    assert part["result_code"] == ResultCode.CAMERA_FAULT and [v["view"] for v in part["views"]] == [0]


def _raw_part(port: int) -> dict:
    """Two views by hand with a raw master, addresses as docs/integrator.md's table lists them."""
    c = RawModbusTcp(port)
    try:
        steps = []
        for view in (0, 1):
            c.write(4, [view])  # VIEW
            c.write(2, [0, 7])  # CYCLE_TAG = 7
            c.write(0, [1])  # TRIGGER
            for _ in range(3000):
                status = c.read(100, 1)[0]
                if status & (Status.VIEW_DONE | Status.RESULT_VALID):
                    break
            steps.append((status, c.read(148, 1)[0]))
            c.write(0, [0])
            c.write(0, [2])  # RESULT_ACK
            c.write(0, [0])
        block = c.read(100, 56)
        return {"steps": steps, "block": block}
    finally:
        c.close()


def test_an_independent_master_drives_two_views_at_the_documented_addresses(tmp_path):
    cfg = _cfg(tmp_path, (10, 50))

    async def main():
        async with running(cfg, inspector_factory=views_factory()) as d:
            return await asyncio.to_thread(_raw_part, port_of(d))

    r = asyncio.run(main())
    (s0, echo0), (s1, echo1) = r["steps"]
    assert s0 & Status.VIEW_DONE and not s0 & Status.RESULT_VALID and echo0 == 0
    assert s1 & Status.RESULT_VALID and s1 & Status.ACCEPT and not s1 & Status.VIEW_DONE and echo1 == 1
    b = r["block"]  # index = address - 100
    assert b[9] == 2  # VIEWS_EXPECTED at 109
    assert b[6] == 0 and b[5] == 1  # RESULT_CODE accept, RESULT_ID 1
    assert struct.unpack(">f", struct.pack(">HH", b[50], b[51]))[0] == pytest.approx(0.5)  # TILT_DEG at 150-151


def test_two_cameras_see_both_views_at_one_trigger_one_handshake(tmp_path):
    cfg = two_camera_config(tmp_path)
    make = views_factory()
    out = _plc_sim(cfg, make, cycles=2)
    assert out["ok"], out
    assert out["views_expected"] == 1  # one trigger per part: the PLC's plain handshake
    assert [c["dx_mm"] for c in out["cycles"]] == [pytest.approx(0.4), pytest.approx(0.6)]  # (10 + 70) / 200, (30 + 90) / 200
    assert [c["result_id"] for c in out["cycles"]] == [1, 2]
    assert make.made[-1].calls == [(0, 10.0), (1, 70.0), (0, 30.0), (1, 90.0)]


def test_a_bundle_naming_a_camera_the_config_lacks_is_refused(tmp_path):
    manifest = two_view_manifest()
    manifest["views"][0]["camera_id"] = "cam7"
    bundle = write_bundle(tmp_path / "two_cams.pinb", manifest, two_view_arrays())
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}]}, frames=(10, 30))
    out = _plc_sim(cfg, views_factory(), cycles=0, recipe=1)
    assert not out["ok"] and out["recipe_load"]["error_code"] == ErrorCode.BUNDLE_INVALID


def test_two_cameras_of_different_sizes_each_sized_by_its_own_view(tmp_path):
    """Each camera's frames are checked against its own view's camera (issue 26, 5): a 100x70 second camera
    beside the 80x60 first one is inspected, and a frame of the first camera's size from it is a bad frame."""
    import cv2
    import numpy as np

    manifest = two_view_manifest()
    manifest["views"][0].update(camera_id="cam1", camera={**manifest["camera"], "width": 100, "height": 70,
                                                          "cx": 49.5, "cy": 34.5})
    arrays = {**two_view_arrays(), "view1_finger_mask_bits": np.packbits(np.zeros(100 * 70, bool))}
    bundle = write_bundle(tmp_path / "two_sizes.pinb", manifest, arrays)
    (tmp_path / "frames1").mkdir()
    for i, (value, shape) in enumerate([(70, (70, 100)), (90, (70, 100)), (50, (60, 80))]):
        cv2.imwrite(str(tmp_path / "frames1" / f"frame_{i:04d}.png"), np.full(shape, value, np.uint8))
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1,
                                  "more_cameras": [{"id": "cam1", "source": "replay", "path": "frames1"}]},
                       frames=(10, 30, 40))
    make = views_factory()
    out = _plc_sim(cfg, make, cycles=3)
    assert [c["code_name"] for c in out["cycles"]] == ["accept", "accept", "camera_fault"], out
    assert [c["dx_mm"] for c in out["cycles"][:2]] == [pytest.approx(0.4), pytest.approx(0.6)]
    assert make.made[-1].calls == [(0, 10.0), (1, 70.0), (0, 30.0), (1, 90.0)]
