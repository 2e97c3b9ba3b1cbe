"""One trigger: grab a frame exposed after it, inspect it (one view, or one of a part's several), publish.

Every failure becomes a reject with a RESULT_CODE and the device error to latch; nothing here raises
to the PLC.  The result block is written first (``RegisterImage.publish_result``), then, off the PLC's
critical path, the page's board, the overlay and, for a reject, the kept frame.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from service.cameras import CameraError, GrabTimeout
from service.cameras.runner import CameraRunner
from service.daemon.log import log_cycle
from service.daemon.recipes import ActiveRecipe
from service.daemon.state import StateDir, now_iso
from service.daemon.worker import Worker
from service.modbus.handshake import RegisterImage
from service.modbus.registers import ErrorCode
from service.vision.overlay import draw_overlay, encode
from service.vision.result import InspectionResult, PinVerdict, ResultCode

log = logging.getLogger("pinspect")


@dataclass
class Outcome:
    """What one grab + inspect gave: the result, the frame (if any) and the device error to latch."""

    result: InspectionResult
    frame: np.ndarray | None = None
    error: ErrorCode | None = None
    timings_ms: dict = field(default_factory=dict)
    measurement: Any = None  # a non-final view's ``ViewMeasurement`` (no result yet: VIEW_DONE)
    frames: tuple = ()  # every frame the trigger grabbed (one per camera), as grabbed


class Cycle:
    """The trigger cycles of one daemon; ``count`` results published so far.

    ``background(fn, *args)`` runs a state write on the I/O thread (failures logged), ``spawn(coro)``
    keeps a task referenced until done, ``overlay_shown()`` says whether the page shows overlays, and
    ``on_result(doc)`` takes each published result's document (last_result.json); ``capture``
    (``service.daemon.capture``) is offered each published result's frames.
    """

    def __init__(self, *, image: RegisterImage, camera: CameraRunner, cameras: dict, worker: Worker, timeouts: dict,
                 metrics, board, state: StateDir, background: Callable, spawn: Callable, overlay_shown: Callable[[], bool],
                 on_result: Callable[[dict], None], capture):
        self.image, self.camera, self.cameras, self._inspect, self.timeouts = image, camera, cameras, worker, timeouts
        self.metrics, self.board, self.state = metrics, board, state
        self._background, self._spawn, self._overlay_shown, self._on_result = background, spawn, overlay_shown, on_result
        self.capture = capture
        self.count = 0
        self._view_frames: list = []  # the current part's earlier views' frames (one camera, several views)

    async def grab_and_inspect(self, r: ActiveRecipe | None, trigger_ns: int, reference, *, view: int | None = None) -> Outcome:
        """Grab a frame exposed after the trigger and inspect it; every failure becomes a reject.

        ``view`` (a recipe of several views): measure that view; the final one is combined with the
        part's earlier views into the result, a non-final one comes back as ``measurement``."""
        if r is None:
            return Outcome(InspectionResult(ResultCode.NO_RECIPE, message="no recipe loaded"), error=ErrorCode.NO_RECIPE)
        if self._inspect.busy:  # an earlier inspection overran and still holds the thread: answer now, not after it
            message = "the inspector is still busy with an earlier frame"
            return Outcome(InspectionResult(ResultCode.TIMEOUT, message=message), error=ErrorCode.INSPECTOR_BEHIND)
        t = self.timeouts
        t0 = time.perf_counter()
        runners = [self.camera] if r.cameras is None else [self.cameras[c] for c in r.cameras]
        try:  # several cameras (views at one trigger): one frame from each, grabbed together
            frames = list(await asyncio.gather(*(c.grab(after_ns=trigger_ns, timeout_s=t["grab_s"]) for c in runners)))
        except GrabTimeout as e:
            return Outcome(InspectionResult(ResultCode.TIMEOUT, message=str(e)), error=ErrorCode.GRAB_TIMEOUT)
        except CameraError as e:
            code = ErrorCode.CAMERA_FAULT if e.lost or not all(c.ok for c in runners) else ErrorCode.BAD_FRAME
            return Outcome(InspectionResult(ResultCode.CAMERA_FAULT, message=str(e)), error=code)
        self.image.frame_acquired()
        out = await self._inspect_grabbed(r, frames, reference, view, t0)
        out.frames = tuple(frames)
        return out

    async def _inspect_grabbed(self, r: ActiveRecipe, frames: list, reference, view: int | None, t0: float) -> Outcome:
        """The grabbed frames, each checked against its view's camera, inspected; every failure a reject."""
        t = self.timeouts
        frame = frames[0]
        views = range(len(frames)) if r.cameras is not None else [view or 0]
        for k, f in zip(views, frames):  # each frame against its own view's camera
            width, height = r.view_size(k)
            if f.shape != (height, width):
                message = f"view {k}: frame {f.shape[1]}x{f.shape[0]} px, the bundle's camera is {width}x{height} px"
                return Outcome(InspectionResult(ResultCode.CAMERA_FAULT, message=message), f, ErrorCode.BAD_FRAME)
        t1 = time.perf_counter()
        timings = {"grab": 1000 * (t1 - t0)}
        if view is not None:
            call = functools.partial(_view_step, r.inspector, view, frame, list(r.pending), r.views, reference)
        else:
            call = functools.partial(r.inspector.inspect, frame if r.cameras is None else frames, reference_g_T_obj=reference)
        try:
            result = await self._inspect.run(call, timeout_s=t["inspect_s"])
        except asyncio.TimeoutError:
            message = f"inspection took longer than {t['inspect_s']} s"
            return Outcome(InspectionResult(ResultCode.TIMEOUT, message=message), frame, ErrorCode.INSPECT_TIMEOUT, timings)
        except Exception as e:  # a bug or an unusable bundle: INTERNAL_ERROR (not a missing part), the daemon goes on
            log.exception("inspection raised")
            message = f"inspection error: {type(e).__name__}: {e}"
            return Outcome(InspectionResult(ResultCode.INTERNAL_ERROR, message=message), frame, ErrorCode.INSPECTION_ERROR, timings)
        timings["inspect"] = 1000 * (time.perf_counter() - t1)
        if view is not None and not isinstance(result, InspectionResult):  # a non-final view, measured
            return Outcome(InspectionResult(ResultCode.ACCEPT, views=r.views), frame, None, timings, measurement=result)
        problem = _implausible(result)
        if problem:
            log.error("inspector: %s", problem)
            return Outcome(InspectionResult(ResultCode.INTERNAL_ERROR, message=problem), frame, ErrorCode.INSPECTION_ERROR, timings)
        return Outcome(result, frame, None, timings)

    async def trigger(self, r: ActiveRecipe | None, args: dict) -> None:
        """One TRIGGER: the part's result, or for a recipe of several views (one camera) one view of it."""
        if r is not None and r.views > 1 and r.cameras is None:
            await self._view(r, args)
            return
        out = await self.grab_and_inspect(r, args["trigger_ns"], r.reference_g_T_obj if r else None)
        self.publish(r, args, out, view=0 if r is None else r.views - 1)

    async def _view(self, r: ActiveRecipe, args: dict) -> None:
        """One view of a part (VIEW, in order): a non-final one ends with VIEW_DONE, the final one (or any
        failure, or a view out of order) with the part's result; the next part starts at view 0."""
        view, expected = args["view"], len(r.pending)
        if view != expected:
            r.pending.clear()
            message = (f"view {view} presented, view {expected} expected (views 0..{r.views - 1} in order); "
                       "the part is rejected, the next starts at view 0")
            log.warning("cycle: %s", message)
            out = Outcome(InspectionResult(ResultCode.VIEW_MISSING, views=r.views, message=message),
                          error=ErrorCode.VIEW_SEQUENCE)
            self.publish(r, args, out, view=view)
            return
        out = await self.grab_and_inspect(r, args["trigger_ns"], r.reference_g_T_obj, view=view)
        frames = self._view_frames[:view] + list(out.frames)
        if out.measurement is not None:
            r.pending.append(out.measurement)
            self._view_frames = frames
            self.image.view_done(view)
            log.info("cycle: view %d of %d measured (%.0f ms), VIEW_DONE", view, r.views, out.timings_ms.get("inspect", 0))
            return
        r.pending.clear()
        self.publish(r, args, out, view=view, frames=frames)

    def publish(self, r: ActiveRecipe | None, args: dict, out: Outcome, *, view: int = 0, frames: list | None = None) -> None:
        """The result block for the PLC, the cycle's log line, and its state files and capture (in the
        background); ``frames`` the part's frames of every view (default the trigger's own)."""
        if out.error is not None:
            self.image.set_error(out.error)
        cycle_ms = (time.monotonic_ns() - args["trigger_ns"]) / 1e6
        result_id = self.image.publish_result(out.result, tag=args["tag"], cycle_ms=cycle_ms, view=view)
        self.count += 1
        self.metrics.observe(out.result.code, cycle_ms)
        error = out.error.name.lower() if out.error else None
        log_cycle(out.result, result_id=result_id, tag=args["tag"], recipe=r.number if r else 0, cycle_ms=cycle_ms,
                  error=error or "")
        doc = {
            **out.result.to_dict(),
            "result_id": result_id,
            "tag": args["tag"],
            "recipe": r.number if r else 0,
            "cycle_ms": cycle_ms,
            "daemon_timings_ms": out.timings_ms,
            "error_code": error,
        }
        self._spawn(self._after(doc, out, r, list(out.frames) if frames is None else frames))

    def abort(self, r: ActiveRecipe | None, args: dict, message: str) -> None:
        """A trigger whose handler raised (a bug): INTERNAL_ERROR to the PLC, so it never waits on BUSY forever."""
        if r is not None:
            r.pending.clear()  # the part's earlier views go with it
        self.image.set_error(ErrorCode.INSPECTION_ERROR)
        result = InspectionResult(ResultCode.INTERNAL_ERROR, message=f"internal error: {message}")
        cycle_ms = (time.monotonic_ns() - args["trigger_ns"]) / 1e6
        result_id = self.image.publish_result(result, tag=args["tag"], cycle_ms=cycle_ms)
        self.metrics.observe(result.code, cycle_ms)
        self.board.post({**result.to_dict(), "result_id": result_id, "tag": args["tag"], "cycle_ms": cycle_ms,
                         "error_code": "inspection_error", "at": now_iso()})

    async def _after(self, doc: dict, out: Outcome, r: ActiveRecipe | None, frames: list) -> None:
        """After a result is published: to the page and a capture in progress at once, then on the I/O thread
        (off the PLC's critical path) its overlay, drawn and encoded once where the page or a kept reject shows
        it, and for a reject the kept frame, overlay and result."""
        doc["at"] = now_iso()
        self.board.post(doc)
        self.capture.offer(r, frames, doc)
        inspector = r.inspector if r else None
        serial = self.board.serial
        reject = not out.result.accept and out.frame is not None
        # drawn only for someone to see it: the page (web.enabled) or a kept reject
        wanted = out.frame is not None and (self._overlay_shown() or (reject and self.state.keep_rejected_frames))
        overlay = await self._background(_overlay, out, inspector) if wanted else None
        self.board.set_overlay(serial, overlay)
        if reject:
            keep = functools.partial(self.state.keep_rejected, out.frame, result_id=doc["result_id"], code_name=doc["code_name"],
                                     overlay=overlay, result=doc)
            path = await self._background(keep)
            doc["rejected_image"] = str(path) if path else None
        self._on_result(doc)


def _overlay(out: Outcome, inspector) -> bytes:
    """The overlay of one result as JPEG (``service.vision.overlay``); runs on the I/O thread."""
    return encode(draw_overlay(out.frame, out.result, inspector), ".jpg", 85)


def _view_step(inspector, view: int, frame: np.ndarray, earlier: list, views: int, reference):
    """On the inspection thread: measure ``view``; a failure or the final view gives the part's result
    (``combine`` with the ``earlier`` views), a non-final view its measurement."""
    m = inspector.measure(view, frame)
    if m.problem is not None:
        return m.problem
    if view < views - 1:
        return m
    return inspector.combine(earlier + [m], reference_g_T_obj=reference)


def _implausible(result) -> str | None:
    """Why an inspector's answer must not reach the PLC (a bug upstream), or None."""
    if not isinstance(result, InspectionResult):
        return f"inspector returned {type(result).__name__}, not an InspectionResult"
    values = (result.correction_dx_mm, result.correction_dy_mm, result.correction_dtheta_deg, result.match_score, result.worst_pin_score)
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
        return f"inspector returned a non-finite value (dx, dy, dθ, scores = {values})"
    if not all(isinstance(p, PinVerdict) for p in result.pins):
        return "inspector returned pins that are not PinVerdicts"
    if result.g_T_obj is not None:
        m = np.asarray(result.g_T_obj, dtype=np.float64)
        if m.size != 16 or not np.all(np.isfinite(m)):
            return f"inspector returned g_T_obj with {m.size} values (16 finite floats expected)"
    return None
