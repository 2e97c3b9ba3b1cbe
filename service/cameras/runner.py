"""Runs a camera off the asyncio loop: one worker thread, reconnection with backoff, state changes reported.

The loop only awaits; every camera call runs on the camera's own worker thread
(``service.daemon.worker``), one at a time, so at most one grab is ever outstanding
(nothing queues up behind a slow camera).  When the camera is missing or lost,
``ok`` is False, grabs fail at once with the fault, and a background task
reopens it after ``initial_s``, doubling up to ``max_s``: a missing camera is a
reported state (CAMERA_OK = 0), never a crash loop.  Each change of state is
reported once through ``on_change(ok, message)``.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from typing import Awaitable, Callable

import numpy as np

from service.cameras.base import Camera, CameraError, GrabTimeout
from service.daemon.worker import Worker

log = logging.getLogger("pinspect.camera")
_GRAB_SLACK_S = 0.5  # beyond the camera's own timeout before the loop gives up on a hung driver


class CameraRunner:
    def __init__(self, camera: Camera, *, initial_s: float, max_s: float, on_change: Callable[[bool, str], None],
                 sleep: Callable[[float], Awaitable] = asyncio.sleep):
        """``sleep``: how the backoff waits (a test passes one that records the delays instead of timing them)."""
        self.camera = camera
        self._sleep = sleep
        self.ok = False
        self.fault = f"{camera.name}: not opened yet"
        self.open_attempts = 0
        self._initial_s, self._max_s = initial_s, max_s
        self._on_change = on_change
        self._worker = Worker(f"camera-{camera.name}")
        self._lost = asyncio.Event()
        self.first_attempt = asyncio.Event()  # set once the first open has succeeded or failed
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._keep_open(), name="camera-reconnect")

    def _set(self, ok: bool, message: str) -> None:
        changed = ok != self.ok or (not ok and message != self.fault)
        self.ok, self.fault = ok, message
        if changed:
            (log.info if ok else log.warning)("camera %s: %s", self.camera.name, "ok" if ok else message)
            self._on_change(ok, message)

    async def _keep_open(self) -> None:
        delay = self._initial_s
        while True:
            self.open_attempts += 1
            try:
                await self._worker.run(self.camera.open)
            except CameraError as e:
                self._set(False, str(e))
            except Exception as e:  # a driver bug must not end reconnection
                self._set(False, f"{self.camera.name}: open failed: {type(e).__name__}: {e}")
            else:
                self._set(True, "")
                self.first_attempt.set()
                delay = self._initial_s
                await self._lost.wait()
                self._lost.clear()
                try:
                    await self._worker.run(self.camera.close)
                except Exception as e:  # the device is gone anyway; reopen regardless
                    log.warning("camera %s: close after loss failed: %s", self.camera.name, e)
                continue
            self.first_attempt.set()
            await self._sleep(delay)
            delay = min(2 * delay, self._max_s)

    async def grab(self, *, after_ns: int, timeout_s: float) -> np.ndarray:
        """A frame exposed after ``after_ns``; raises ``CameraError`` / ``GrabTimeout``."""
        if not self.ok:
            raise CameraError(self.fault)
        call = functools.partial(self.camera.grab, after_ns=after_ns, timeout_s=timeout_s)
        try:
            frame = await asyncio.wait_for(self._worker.run(call), timeout_s + _GRAB_SLACK_S)
            self._worker.submit(self.camera.prefetch)
            return frame
        except asyncio.TimeoutError:
            raise GrabTimeout(f"{self.camera.name}: grab did not return within {timeout_s} s") from None
        except CameraError as e:
            if e.lost:
                self._set(False, str(e))
                self._lost.set()
            raise
        except Exception as e:  # a driver bug: treat the camera as lost and reopen it
            message = f"{self.camera.name}: grab failed: {type(e).__name__}: {e}"
            self._set(False, message)
            self._lost.set()
            raise CameraError(message) from None

    async def preview(self, *, timeout_s: float) -> np.ndarray:
        """A live-view frame (``Camera.preview``) on the camera's thread; raises ``CameraError`` /
        ``asyncio.TimeoutError``.  A failure here is not a camera fault: the next grab decides that."""
        if not self.ok:
            raise CameraError(self.fault)
        call = functools.partial(self.camera.preview, timeout_s=timeout_s)
        return await asyncio.wait_for(self._worker.run(call), timeout_s + _GRAB_SLACK_S)

    async def stop(self, timeout_s: float = 1.0) -> None:
        """End reconnection and close the camera, waiting at most ``timeout_s`` for a hung driver."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        try:
            await asyncio.wait_for(self._worker.run(self.camera.close), timeout_s)
        except (asyncio.TimeoutError, Exception):
            log.warning("camera %s: close did not finish in %.1f s", self.camera.name, timeout_s)
        self._worker.close()
