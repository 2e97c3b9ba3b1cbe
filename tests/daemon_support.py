"""Shared by the daemon tests: bundles, frames, configs, a scripted inspector and a running daemon.

The daemon runs for real (config loader, register image, pymodbus TCP server on
127.0.0.1 with an ephemeral port, replay camera, state folder, worker threads);
only the inspection is scripted (``ScriptedInspector``): these tests are about the
daemon, not the vision (``test_daemon_inspection`` runs the real inspector).
"""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import yaml

from service.daemon.config import load_config
from service.daemon.in_process import running as app_running
from service.vision.result import InspectionResult, PinVerdict, ResultCode


def write_frames(folder: Path, values, shape=(60, 80)) -> Path:
    """frame_NNNN.png with a constant grey value each (plus a truth .json the device must ignore)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, v in enumerate(values):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), np.full(shape, v, np.uint8))
        (folder / f"frame_{i:04d}.json").write_text("{}")
    return folder


class ScriptedInspector:
    """Answers from the frame's grey value v: dx = v/100 mm, dy = -0.5 mm, dθ = 1.25°; v >= 200 bends pin 2.

    ``delay_s`` makes inspection slow, ``error`` makes it raise; every call's
    reference pose is recorded in ``references``.
    """

    def __init__(self, bundle, *, delay_s: float = 0.0, error: Exception | None = None):
        self.bundle = bundle
        self.delay_s, self.error = delay_s, error
        self.references: list = []

    def inspect(self, image, *, reference_g_T_obj=None) -> InspectionResult:
        self.references.append(None if reference_g_T_obj is None else np.array(reference_g_T_obj))
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.error is not None:
            raise self.error
        v = float(image.mean())
        bent = v >= 200
        pins = tuple(PinVerdict(index=i, ok=not (bent and i == 2), tip_deviation_mm=0.3 if bent and i == 2 else 0.01) for i in range(4))
        g_T_obj = np.eye(4)
        g_T_obj[:3, 3] = [v / 100, -0.5, 0.0]
        return InspectionResult(
            code=ResultCode.PIN_DEFECT if bent else ResultCode.ACCEPT,
            correction_dx_mm=v / 100,
            correction_dy_mm=-0.5,
            correction_dtheta_deg=1.25,
            match_score=0.9,
            worst_pin_score=0.2 if bent else 0.95,
            pins=pins,
            g_T_obj=tuple(g_T_obj.ravel()),
        )


def factory(**kwargs):
    """An inspector_factory that remembers the inspectors it made (``made``)."""
    made = []

    def make(bundle):
        made.append(ScriptedInspector(bundle, **kwargs))
        return made[-1]

    make.made = made
    return make


def free_port() -> int:
    """A loopback port nobody listens on just now (the config refuses port 0: no PLC could find it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(tmp_path: Path, extra: dict | None = None, *, frames=(10, 20, 30), name="pinspect.yaml") -> dict:
    """A device config file in ``tmp_path`` (replay camera, a free loopback port), loaded by the real loader."""
    if frames is not None and not (tmp_path / "frames").exists():
        write_frames(tmp_path / "frames", frames)
    doc = {
        "modbus": {"host": "127.0.0.1", "port": free_port()},
        "camera": {"source": "replay", "path": "frames", "reconnect_initial_s": 0.05, "reconnect_max_s": 0.2},
        "timeouts": {"grab_s": 0.5, "inspect_s": 0.5, "recipe_load_s": 5},
        "state": {"dir": "state"},
        "bundles": {"allow_unsigned": True},  # the tests' bundles are unsigned; signing is tested on its own
        "web": {"port": free_port()},  # the page and /metrics, on loopback
    }
    for key, value in (extra or {}).items():
        if isinstance(value, dict) and isinstance(doc.get(key), dict):
            doc[key] = {**doc[key], **value}
        else:
            doc[key] = value
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return load_config(path)


def running(cfg: dict, **kwargs):
    """A started daemon (port open, ONLINE); stopped and awaited on exit."""
    return app_running(cfg, start_timeout_s=10, stop_timeout_s=5, **kwargs)


def port_of(daemon) -> int:
    return daemon.endpoint.tcp_address[1]


async def wait_until(predicate, timeout_s: float = 5.0, interval_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(interval_s)


class ScriptedViews:
    """A two-view inspector (``measure`` per view, ``combine`` per part) answering from the frames' grey values:
    dx = mean of the views' values / 100 mm, tilt = view 1's value / 100 deg; a view of grey 0 is a camera fault.
    ``calls`` records (view, grey value) per measured view."""

    view_count = 2

    def __init__(self, bundle):
        self.bundle = bundle
        self.calls: list = []

    def measure(self, view, image):
        v = float(image.mean())
        self.calls.append((view, v))
        problem = InspectionResult(ResultCode.CAMERA_FAULT, message=f"view {view}: black frame") if v == 0 else None
        return SimpleNamespace(view=view, value=v, problem=problem)

    def inspect(self, images, *, reference_g_T_obj=None) -> InspectionResult:
        """Both views at one trigger (two cameras)."""
        return self.combine([self.measure(k, im) for k, im in enumerate(images)])

    def combine(self, measured, *, reference_g_T_obj=None) -> InspectionResult:
        assert [m.view for m in measured] == [0, 1]
        values = [m.value for m in measured]
        return InspectionResult(code=ResultCode.ACCEPT, correction_dx_mm=sum(values) / 200, match_score=0.9, views=2,
                                tilt_deg=values[1] / 100, pins=(PinVerdict(index=1, ok=True),), g_T_obj=tuple(np.eye(4).ravel()))


def views_factory():
    made = []

    def make(bundle):
        made.append(ScriptedViews(bundle))
        return made[-1]

    make.made = made
    return make


def two_camera_config(tmp_path: Path, frames=(10, 30), frames1=(70, 90)) -> dict:
    """A config whose recipe 1 is a two-view bundle of two cameras (view 1 seen by ``cam1``, a second replay
    camera serving ``frames1``), loaded at start."""
    from bundle_support import two_view_arrays, two_view_manifest

    from service.bundle.archive import write_bundle

    manifest = two_view_manifest()
    manifest["views"][0]["camera_id"] = "cam1"
    bundle = write_bundle(tmp_path / "two_cams.pinb", manifest, two_view_arrays())
    write_frames(tmp_path / "frames1", frames1)
    return write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(bundle)}], "startup_recipe": 1,
                                   "more_cameras": [{"id": "cam1", "source": "replay", "path": "frames1"}]}, frames=frames)
