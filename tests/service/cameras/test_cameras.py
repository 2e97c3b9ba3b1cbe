"""Image sources: replay order and looping, folder/file sources, bad frames, depthai without a device,
and the runner's reconnection with backoff off the event loop."""

import asyncio
import struct
import sys
import time

import cv2
import numpy as np
import pytest

from service.cameras import CameraError, FolderCamera, GrabTimeout, ReplayCamera, make_camera
from service.cameras.base import Camera
from service.cameras.depthai_camera import DepthaiCamera
from service.cameras.images import image_size, read_frame_file
from service.cameras.runner import CameraRunner
from service.core.errors import UserError

DEPTHAI = {
    "device": "", "socket": "CAM_A", "width": 640, "height": 400, "fps": 10.0,
    "focus": 120, "exposure_us": 2000, "iso": 400, "search_timeout_ms": 200,
}


def _grab(cam):
    return cam.grab(after_ns=time.monotonic_ns(), timeout_s=0.5)


def test_replay_serves_frames_in_number_order_and_ignores_truth(tmp_path):
    for n, v in ((10, 30), (2, 10), (3, 20)):
        cv2.imwrite(str(tmp_path / f"frame_{n:04d}.png"), np.full((4, 5), v, np.uint8))
        (tmp_path / f"frame_{n:04d}.json").write_text("{}")
    (tmp_path / "set.json").write_text("{}")
    (tmp_path / "contact_sheet.png").write_bytes(b"not a frame")
    cam = ReplayCamera(tmp_path, loop=True)
    cam.open()
    assert [int(_grab(cam)[0, 0]) for _ in range(4)] == [10, 20, 30, 10]
    once = ReplayCamera(tmp_path, loop=False)
    once.open()
    [_grab(once) for _ in range(3)]
    with pytest.raises(CameraError) as e:
        _grab(once)
    assert e.value.lost and "loop: false" in str(e.value)


def test_prefetch_decodes_ahead_without_changing_the_order(tmp_path):
    for n, v in enumerate((10, 20, 30)):
        cv2.imwrite(str(tmp_path / f"frame_{n:04d}.png"), np.full((4, 5), v, np.uint8))
    cam = ReplayCamera(tmp_path, loop=True)
    cam.open()
    seen = []
    for _ in range(5):
        cam.prefetch()
        seen.append(int(_grab(cam)[0, 0]))
    assert seen == [10, 20, 30, 10, 20]
    once = ReplayCamera(tmp_path, loop=False)
    once.open()
    for _ in range(3):
        _grab(once)
        once.prefetch()  # past the end: nothing to decode, no error here
    with pytest.raises(CameraError):
        _grab(once)


def test_replay_of_a_missing_or_empty_folder_is_a_camera_fault(tmp_path):
    for path in (tmp_path / "nope", tmp_path):
        with pytest.raises(CameraError) as e:
            ReplayCamera(path).open()
        assert e.value.lost


def test_folder_source_file_16_bit_and_colour(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.full((6, 7), 40000, np.uint16))
    cv2.imwrite(str(tmp_path / "b.png"), np.dstack([np.full((6, 7), v, np.uint8) for v in (0, 255, 0)]))
    cam = FolderCamera(tmp_path)
    cam.open()
    a, b = _grab(cam), _grab(cam)
    assert a.dtype == np.uint16 and a.shape == (6, 7) and a[0, 0] == 40000
    assert b.dtype == np.uint8 and b.shape == (6, 7) and b[0, 0] == 150  # BGR (0,255,0) -> grey
    one = FolderCamera(tmp_path / "a.png")
    one.open()
    assert _grab(one).shape == (6, 7)


def test_a_corrupt_frame_is_a_bad_frame_not_a_lost_camera(tmp_path):
    (tmp_path / "frame_0000.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    cam = ReplayCamera(tmp_path)
    cam.open()
    with pytest.raises(CameraError) as e:
        _grab(cam)
    assert not e.value.lost and "cannot be decoded as an image" in str(e.value)


def test_depthai_package_missing_is_a_clear_fault(monkeypatch):
    monkeypatch.setitem(sys.modules, "depthai", None)  # import depthai -> ImportError
    with pytest.raises(CameraError) as e:
        make_camera({"source": "depthai", "depthai": DEPTHAI}).open()
    assert "depthai package is not installed" in str(e.value)


def test_depthai_without_a_device_is_a_fault_not_a_crash(monkeypatch):
    pytest.importorskip("depthai")
    monkeypatch.setenv("DEPTHAI_SEARCH_TIMEOUT", "200")
    cam = DepthaiCamera(DEPTHAI)
    with pytest.raises(CameraError) as e:
        cam.open()
    assert e.value.lost and str(e.value).startswith("depthai: ")
    cam.close()
    with pytest.raises(CameraError):
        _grab(cam)


def test_depthai_rejects_an_unknown_socket():
    pytest.importorskip("depthai")
    with pytest.raises(CameraError, match="unknown camera socket 'CAM_Z'"):
        DepthaiCamera({**DEPTHAI, "socket": "CAM_Z"}).open()


class _Flaky(Camera):
    """Fails to open ``failures`` times, then serves; ``hang_s`` makes a grab hang."""

    name = "flaky"

    def __init__(self, failures=0, hang_s=0.0):
        self.failures, self.hang_s, self.opens = failures, hang_s, []

    def open(self):
        self.opens.append(time.monotonic())
        if len(self.opens) <= self.failures:
            raise CameraError("flaky: not there")

    def grab(self, *, after_ns, timeout_s):
        time.sleep(self.hang_s)
        return np.zeros((2, 2), np.uint8)

    def close(self):
        pass


def test_runner_reconnects_with_doubling_backoff_and_keeps_the_loop_free():
    cam = _Flaky(failures=3)
    changes, waits = [], []

    async def sleep(s):  # the backoff's waits, recorded (no wall-clock bound a loaded machine could miss)
        waits.append(s)
        await asyncio.sleep(0.01)

    async def main():
        runner = CameraRunner(cam, initial_s=0.05, max_s=0.1, on_change=lambda ok, m: changes.append(ok), sleep=sleep)
        runner.start()
        ticks = 0
        while not runner.ok:  # the loop keeps running while the camera is retried
            ticks += 1
            await asyncio.sleep(0.005)
        frame = await runner.grab(after_ns=time.monotonic_ns(), timeout_s=1)
        await runner.stop()
        return ticks, frame

    ticks, frame = asyncio.run(main())
    assert len(cam.opens) == 4 and ticks > 1
    assert waits == [0.05, 0.1, 0.1]  # doubling, capped at max_s
    assert changes == [False, True]  # each change reported once, not every retry
    assert frame.shape == (2, 2)


@pytest.mark.wallclock
def test_runner_grab_that_hangs_times_out_without_blocking():
    async def main():
        runner = CameraRunner(_Flaky(hang_s=0.8), initial_s=0.05, max_s=0.1, on_change=lambda ok, m: None)
        runner.start()
        await runner.first_attempt.wait()
        t0 = time.monotonic()
        with pytest.raises(GrabTimeout):
            await runner.grab(after_ns=time.monotonic_ns(), timeout_s=0.05)
        elapsed = time.monotonic() - t0
        await runner.stop(timeout_s=0.1)
        return elapsed

    assert asyncio.run(main()) < 0.75  # grab timeout + the runner's 0.5 s slack for a hung driver


def test_a_colour_frame_is_read_as_grey_and_the_cli_inspects_it(led, tmp_path):
    """Issue 26 case 9: a colour PNG is a frame like the camera's (converted to grey), not "not readable";
    a frame of another size is named width x height, as the bundle's camera is."""
    import json
    import subprocess

    grey = cv2.imread(str(led / "set" / "frame_0000.png"), cv2.IMREAD_UNCHANGED)
    grey8 = grey if grey.dtype == np.uint8 else (grey >> 8).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "colour.png"), cv2.cvtColor(grey8, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(tmp_path / "small.png"), grey8[:100, :300])
    cam = FolderCamera(tmp_path / "colour.png")
    cam.open()
    frame = cam.grab(after_ns=0, timeout_s=1)
    assert frame.ndim == 2 and frame.shape == grey.shape

    def inspect(name):
        out = subprocess.run([sys.executable, "-m", "service.cli", "inspect", str(led / "led5mm.pinb"), str(tmp_path / name),
                              "--json"], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)["results"][0]

    assert inspect("colour.png")["code_name"] != "camera_fault"
    h, w = grey.shape
    assert inspect("small.png")["message"] == f"frame 300x100 px, the bundle's camera is {w}x{h}"


_FORMATS = (".png", ".tif", ".bmp", ".jpg", ".pgm")


def _huge_header(suffix: str, side: int = 20000) -> bytes:
    """The first bytes of a ``side`` x ``side`` image file of each format: all a size check may read."""
    if suffix == ".png":
        return b"\x89PNG\r\n\x1a\n" + struct.pack(">I4sII", 13, b"IHDR", side, side) + bytes(40)
    if suffix == ".tif":  # little-endian, one IFD at 8: ImageWidth and ImageLength as LONG
        return (b"II*\0" + struct.pack("<IH", 8, 2) + struct.pack("<HHII", 256, 4, 1, side)
                + struct.pack("<HHII", 257, 4, 1, side) + bytes(40))
    if suffix == ".bmp":
        return b"BM" + bytes(12) + struct.pack("<Iii", 40, side, -side) + bytes(40)
    if suffix == ".jpg":  # SOI, an APP0 segment, then a baseline start of frame
        return (b"\xff\xd8\xff\xe0" + struct.pack(">H", 16) + b"JFIF\0" + bytes(9)
                + b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, side, side, 1) + bytes(40))
    return b"P5\n# made by a test\n%d %d\n255\n" % (side, side) + bytes(40)


@pytest.mark.parametrize("suffix", _FORMATS)
def test_every_format_s_size_comes_from_its_header_and_a_huge_one_is_never_decoded(tmp_path, suffix):
    """Issue 29 case 8: OpenCV's own files of each format decode at their size; a 20000x20000 header is a bad
    frame named with its size, without or with a recipe, in well under the time a decode would take."""
    real = tmp_path / f"real{suffix}"
    cv2.imwrite(str(real), np.full((6, 7), 90, np.uint8))
    assert image_size(real) == (7, 6)
    cam = FolderCamera(real)
    cam.frame_size = (7, 6)
    cam.open()
    assert _grab(cam).shape == (6, 7)
    huge = tmp_path / f"huge{suffix}"
    huge.write_bytes(_huge_header(suffix))
    for size, expected in ((None, "at most 8192 px a side"), ((80, 60), "the recipe's camera is 80x60")):
        cam = FolderCamera(huge)
        cam.frame_size = size
        cam.open()
        t0 = time.perf_counter()
        with pytest.raises(CameraError, match=f"huge{suffix} is 20000x20000 px, {expected}; not decoded") as e:
            _grab(cam)
        assert not e.value.lost and time.perf_counter() - t0 < 0.1


def test_a_file_of_no_known_format_is_a_bad_frame_not_decoded(tmp_path):
    (tmp_path / "a.png").write_bytes(b"RIFF\0\0\0\0WEBPVP8 " + bytes(64))  # OpenCV would try WebP
    cam = FolderCamera(tmp_path)
    cam.open()
    with pytest.raises(CameraError, match="no PNG, TIFF, BMP, JPEG or PNM header naming its size"):
        _grab(cam)


def test_inspect_and_teach_refuse_a_20000_px_png_in_one_line_without_decoding_it(tmp_path):
    """`pinspect inspect` and `teach --frame` read frames through ``read_frame_file``: a real 20000x20000 PNG
    (400 MB decoded, 1.4 GB through the pipeline before) is one line, exit 2, within the device's memory."""
    from bundle_support import command_peaks, make_bundle
    from image_support import png_of_zeros

    huge = tmp_path / "huge.png"
    png_of_zeros(huge, 20000, 20000)
    bundle = make_bundle(tmp_path / "b.pinb")
    (run,), peak_mb = command_peaks([["inspect", str(bundle), str(huge)]])
    assert run["rc"] == 2 and peak_mb < 150, (run, peak_mb)
    with pytest.raises(UserError, match=r"^--frame .*huge.png is 20000x20000 px, at most 8192 px a side; not decoded$"):
        read_frame_file(huge, "--frame")
