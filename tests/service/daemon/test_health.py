"""The daemon's health as systemd and the PLC see it: a stuck inspection stops the watchdog (so systemd
restarts the service) and shows as READY off + ERROR_CODE INSPECTOR_BEHIND; wrong-size frames are bad
frames (RESULT_CODE 5, ERROR_CODE 10), refused from the PNG header before decoding; `plc-sim` exits
non-zero when its recipe load failed."""

import asyncio
import logging
import socket
import sys
import time

import cv2
import numpy as np
import pytest
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, write_config, write_frames
from image_support import png_of_zeros

from service.cameras import CameraError
from service.cameras.images import FolderCamera
from service.daemon.systemd_notify import Notifier
from service.modbus.client import PlcClient
from service.modbus.plc_sim import run_plc_sim
from service.modbus.registers import Control, ErrorCode, Status


def _recipe(tmp_path):
    return {"recipes": [{"number": 1, "bundle": str(make_bundle(tmp_path / "b.pinb"))}], "startup_recipe": 1}


def _drain(sock) -> list[bytes]:
    out = []
    sock.settimeout(0.001)
    while True:
        try:
            out.append(sock.recv(4096))
        except socket.timeout:
            return out


@pytest.mark.wallclock
def test_a_stuck_inspection_stops_the_watchdog_withholds_ready_and_answers_triggers_at_once(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"}, use_library=False)  # a ping every 50 ms
    cfg = write_config(tmp_path, {**_recipe(tmp_path), "timeouts": {"inspect_s": 0.2}, "heartbeat_ms": 50})
    stuck_s = 2.0

    async def main():
        async with running(cfg, inspector_factory=factory(delay_s=stuck_s), notifier=notifier) as d:
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                await asyncio.sleep(0.2)
                healthy_pings = _drain(sock).count(b"WATCHDOG=1")
                t0 = time.monotonic()
                first = await run_plc_sim("127.0.0.1", port_of(d), cycles=1, clear_error=False)
                await asyncio.sleep(0.1)
                early = _drain(sock)  # sent while the inspection was still within its timeout, and as it overran
                await asyncio.sleep(1.4)  # the inspection thread is still in its 2 s call
                stuck = {"pings": _drain(sock), "early": early, "status": Status(await plc.status()),
                         "error": (await plc.device_block())["ERROR_CODE"], "healthy": d.healthy()}
                t1 = time.perf_counter()  # a PLC that triggers anyway is answered now, not after the stuck call
                await plc.control(Control.TRIGGER)
                await plc.wait_for(on=Status.RESULT_VALID, timeout_s=1)
                second = {"ms": 1000 * (time.perf_counter() - t1), **await plc.device_block()}
                await plc.control(0)
                await asyncio.sleep(max(0.0, stuck_s + 0.4 - (time.monotonic() - t0)))
                after = {"pings": _drain(sock), "status": Status(await plc.status()), "healthy": d.healthy()}
                return healthy_pings, first, stuck, second, after

    try:
        healthy_pings, first, stuck, second, after = asyncio.run(main())
    finally:
        sock.close()
    assert healthy_pings >= 2
    assert first["cycles"][0]["code_name"] == "timeout" and first["cycles"][0]["error_code"] == ErrorCode.INSPECT_TIMEOUT
    assert b"WATCHDOG=1" not in stuck["pings"] and not stuck["healthy"]  # systemd's WatchdogSec runs out: restart
    assert any(b"inspector behind (not READY)" in m for m in stuck["early"])  # the STATUS= line says why
    assert Status.READY not in stuck["status"] and Status.ONLINE in stuck["status"]
    assert stuck["error"] == ErrorCode.INSPECTOR_BEHIND
    assert second["RESULT_CODE"] == 4 and second["ERROR_CODE"] == ErrorCode.INSPECTOR_BEHIND and second["ms"] < 150
    assert b"WATCHDOG=1" in after["pings"] and after["healthy"] and Status.READY in after["status"]


@pytest.mark.parametrize("source, suffix, message", [
    ("replay", None, "frame_0000.png is 40x30 px, the recipe's camera is 80x60; not decoded"),  # from the PNG header
    ("folder", ".bmp", "frame.bmp is 40x30 px, the recipe's camera is 80x60; not decoded"),  # every format's header
])
def test_a_wrong_size_frame_is_a_camera_fault_with_error_code_bad_frame(tmp_path, caplog, source, suffix, message):
    caplog.set_level(logging.INFO)
    frames = write_frames(tmp_path / "frames", (10,), shape=(30, 40))  # the bundle's camera is 80x60
    if suffix:
        cv2.imwrite(str(frames / f"frame{suffix}"), cv2.imread(str(frames / "frame_0000.png")))
        (frames / "frame_0000.png").unlink()
    cfg = write_config(tmp_path, {**_recipe(tmp_path), "camera": {"source": source}})

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            out = await run_plc_sim("127.0.0.1", port_of(d), cycles=1)
            return out["cycles"][0], d.camera.camera.frame_size

    cycle, expected = asyncio.run(main())
    assert cycle["result_code"] == 5 and cycle["error_code"] == ErrorCode.BAD_FRAME and expected == (80, 60)
    assert message in caplog.text


@pytest.mark.wallclock
def test_a_png_larger_than_the_recipe_camera_is_refused_from_its_header_before_decoding(tmp_path):
    small = tmp_path / "small.png"
    png_of_zeros(small, 81, 60)
    assert cv2.imread(str(small), cv2.IMREAD_UNCHANGED).shape == (60, 81)  # a valid PNG
    huge = tmp_path / "huge.png"
    png_of_zeros(huge, 20000, 20000)  # 400 MB decoded, 0.4 MB on disk
    for file, size, message in ((small, (80, 60), "small.png is 81x60 px, the recipe's camera is 80x60; not decoded"),
                                (huge, (80, 60), "huge.png is 20000x20000 px, the recipe's camera is 80x60"),
                                (huge, None, "huge.png is 20000x20000 px, at most 8192 px a side")):
        camera = FolderCamera(file)
        camera.frame_size = size
        camera.open()
        t0 = time.perf_counter()
        with pytest.raises(CameraError, match=message) as e:
            camera.grab(after_ns=0, timeout_s=1)
        assert not e.value.lost and time.perf_counter() - t0 < 0.1
    right = tmp_path / "right.png"
    cv2.imwrite(str(right), np.zeros((60, 80), np.uint8))
    camera = FolderCamera(right)
    camera.frame_size = (80, 60)
    camera.open()
    assert camera.grab(after_ns=0, timeout_s=1).shape == (60, 80)


def test_plc_sim_exits_non_zero_when_its_recipe_load_failed(tmp_path):
    cfg = write_config(tmp_path, _recipe(tmp_path))

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "service.cli", "plc-sim", "--port", str(port_of(d)), "--recipe", "999",
                "--cycles", "0", stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
            out, err = await asyncio.wait_for(proc.communicate(), 60)
            return proc.returncode, out.decode()

    rc, out = asyncio.run(main())
    assert rc == 1 and "recipe 999: FAILED (recipe_unknown)" in out and "error: recipe 999: RECIPE_FAILED (recipe_unknown)" in out
