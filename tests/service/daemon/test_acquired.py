"""STATUS ACQUIRED (b13): raised once the cycle's frame is exposed, before RESULT_VALID, cleared like TRIGGER_ACK.

A real daemon and Modbus server; the camera is a test source whose exposure takes a while and that
records when it ended, and the inspection is slow, so that the three moments are far apart; a master
polls STATUS over TCP the whole time.
"""

import asyncio
import threading
import time

import numpy as np
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, write_config

from service.cameras.base import Camera
from service.modbus.client import PlcClient
from service.modbus.registers import Control, Status


class _SlowExposure(Camera):
    """Every grab 'exposes' for ``exposure_s`` and records the monotonic time its exposure ended."""

    name = "slow-exposure"

    def __init__(self, exposure_s: float):
        self.exposure_s, self.exposed_at = exposure_s, []
        self.lock = threading.Lock()

    def open(self):
        pass

    def close(self):
        pass

    def grab(self, *, after_ns, timeout_s):
        time.sleep(self.exposure_s)
        with self.lock:
            self.exposed_at.append(time.monotonic())
        return np.full((60, 80), 20, np.uint8)


def test_acquired_rises_after_the_exposure_and_before_result_valid_and_clears_with_trigger(tmp_path):
    cfg = write_config(tmp_path, {"recipes": [{"number": 1, "bundle": str(make_bundle(tmp_path / "p.pinb"))}],
                                  "startup_recipe": 1, "timeouts": {"grab_s": 2, "inspect_s": 2}})
    camera = _SlowExposure(0.3)

    async def main():
        async with running(cfg, inspector_factory=factory(delay_s=0.4), camera=camera) as d:
            async with PlcClient("127.0.0.1", port_of(d), poll_s=0.002) as plc:
                await plc.wait_for(on=Status.READY, timeout_s=5)
                seen = []  # (monotonic time, STATUS) of every poll
                await plc.control(Control.TRIGGER)
                t_trigger = time.monotonic()
                while not (s := await plc.status()) & Status.RESULT_VALID:
                    seen.append((time.monotonic(), s))
                seen.append((time.monotonic(), s))
                still = await plc.status()  # TRIGGER still held: ACQUIRED stays with the result
                await plc.control(0)
                after = await plc.wait_for(off=Status.TRIGGER_ACK, timeout_s=2)
                return t_trigger, seen, still, after

    t_trigger, seen, still, after = asyncio.run(main())
    [exposed] = camera.exposed_at
    first_acquired = next(t for t, s in seen if s & Status.ACQUIRED)
    first_valid = next(t for t, s in seen if s & Status.RESULT_VALID)
    # never during the exposure, always before the result (the slow inspection lies between)
    assert all(not s & Status.ACQUIRED for t, s in seen if t < exposed)
    assert t_trigger < exposed <= first_acquired < first_valid
    assert any(s & Status.ACQUIRED and s & Status.BUSY and not s & Status.RESULT_VALID for _, s in seen)
    assert still & Status.ACQUIRED and still & Status.RESULT_VALID
    assert not after & Status.ACQUIRED  # cleared with TRIGGER_ACK when TRIGGER fell


def test_no_frame_no_acquired(tmp_path):
    """A trigger without a recipe gets its reject with RESULT_VALID but never ACQUIRED: no frame was taken."""
    cfg = write_config(tmp_path)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            async with PlcClient("127.0.0.1", port_of(d), poll_s=0.002) as plc:
                await plc.wait_for(on=Status.READY, timeout_s=5)
                await plc.control(Control.TRIGGER)
                seen = [await plc.wait_for(on=Status.RESULT_VALID, timeout_s=5)]
                seen.append(await plc.status())
                await plc.control(0)
                return seen

    assert not any(s & Status.ACQUIRED for s in asyncio.run(main()))
