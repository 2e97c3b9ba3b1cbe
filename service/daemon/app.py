"""The daemon (``pinspect run``): the whole start and stop order, the command loop, one inspection cycle.

Start: state folder -> camera (opens and reconnects in the background) ->
Modbus port -> start-up recipe (while ONLINE = 0) -> the camera's first open
tried -> ONLINE/READY -> heartbeat, command loop, watchdog -> systemd READY=1.  The daemon is READY to systemd once the port is
open, whether or not a recipe loaded: a bad bundle or a missing camera is a
state the PLC sees (RECIPE_FAILED / CAMERA_OK = 0 and ERROR_CODE, triggers
answered with a reject), not a reason to exit and be restarted in a loop.

Stop (SIGTERM/SIGINT): systemd STOPPING=1 -> ONLINE/READY off -> tasks
cancelled -> Modbus closed -> camera closed (at most 1 s) -> status saved.
A cycle in progress is abandoned (its thread is a daemon thread); the whole
stop takes well under systemd's 2 s budget.

Commands come from the register image (``service.modbus.handshake``) through
one queue and run one at a time; blocking work runs on worker threads, never
on the loop.  The inspection itself is ``inspector_factory(bundle).inspect(...)``
and returns a frozen ``InspectionResult``; nothing here but ``service.modbus.server``
touches pymodbus.  A recipe naming a ``part`` follows the bundle store's active version
(``service.bundle.store``): the pointer's mtime is checked before each trigger and a new
activation loaded then, so no restart is needed; if it fails to load the old one keeps serving.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from service.core import transforms as T
from service.bundle.archive import Bundle, BundleError
from service.bundle.contract import view_count
from service.bundle.store import store_for
from service.cameras import Camera, CameraError, GrabTimeout, make_camera
from service.cameras.runner import CameraRunner
from service.daemon.log import log_cycle
from service.core.errors import UserError
from service.modbus.handshake import Command, RegisterImage
from service.modbus.registers import ErrorCode, Status
from service.vision.result import InspectionResult, PinVerdict, ResultCode
from service.daemon.state import StateDir, now_iso
from service.daemon.systemd_notify import Notifier
from service.daemon.worker import Worker
from service.vision.overlay import draw_overlay, encode

log = logging.getLogger("pinspect")

_CAMERA_FIRST_OPEN_S = 15.0  # longest wait for the camera's first open before going online anyway
_WATCHDOG_SLACK_S = 2.0  # a command may run this much past its own timeouts before the watchdog stops
_BEHIND_REPORT_S = 1.0  # an inspection this far past its timeout latches ERROR_CODE INSPECTOR_BEHIND
_SWITCH_INTERVAL_S = 0.0005  # GIL hand-over while the daemon runs (Python's default is 5 ms)
_LAST_RESULT_PERIOD_S = 1.0  # last_result.json is rewritten at most this often (flash wear), the newest wins
_IDLE_QUIET_S = 0.5  # the page's live view takes a frame only this long after the last command ended


def default_inspector_factory(bundle: Bundle):
    """``service.vision.pipeline.Inspector(bundle)`` (a bundle of several views: ``multi_view.MultiViewInspector``),
    imported only when a recipe loads; the matcher's compiled kernels warm up in the background meanwhile
    (triggers before are served by their numpy form)."""
    from service.vision import kernels

    kernels.start_warm_up()
    if view_count(bundle.manifest) > 1:
        from service.vision.multi_view import MultiViewInspector

        return MultiViewInspector(bundle)
    from service.vision.pipeline import Inspector

    return Inspector(bundle)


@dataclass
class ActiveRecipe:
    number: int
    bundle: Bundle
    inspector: Any
    reference_g_T_obj: np.ndarray | None  # taught 4x4 in-hand pose (mm), None = the bundle's nominal grasp
    part: str = ""  # from the bundle store: follows the part's active version
    pointer_mtime_ns: int | None = None  # the store's active pointer when this bundle was resolved
    views: int = 1  # views per part (VIEWS_EXPECTED)
    cameras: tuple | None = None  # views of different cameras: each view's camera id, all grabbed at one trigger
    pending: list = field(default_factory=list)  # the current part's views measured so far (several views)


@dataclass
class _Outcome:
    """What one grab + inspect gave: the result, the frame (if any) and the device error to latch."""

    result: InspectionResult
    frame: np.ndarray | None = None
    error: ErrorCode | None = None
    timings_ms: dict = field(default_factory=dict)
    measurement: Any = None  # a non-final view's ``ViewMeasurement`` (no result yet: VIEW_DONE)


class Daemon:
    """One device: config (``service.daemon.config``), camera, Modbus, state; ``await run(stop)``."""

    def __init__(
        self,
        config: dict,
        *,
        inspector_factory: Callable[[Bundle], Any] = default_inspector_factory,
        camera: Camera | None = None,
        notifier: Notifier | None = None,
    ):
        self.cfg = config
        self.inspector_factory = inspector_factory
        self.notifier = notifier or Notifier()
        self.image = RegisterImage(word_order=config["modbus"]["word_order"], on_command=self._on_command)
        st = config["state"]
        self.state = StateDir(
            st["dir"], keep_rejected=st["keep_rejected"], max_files=st["rejected_max_files"], max_mb=st["rejected_max_mb"]
        )
        cam = config["camera"]
        self.camera = CameraRunner(
            camera or make_camera(cam),
            initial_s=cam["reconnect_initial_s"],
            max_s=cam["reconnect_max_s"],
            on_change=self._camera_changed,
        )
        # further cameras (two-camera views), by id; the main one is ``self.camera``
        self.cameras = {cam["id"]: self.camera, **{
            c["id"]: CameraRunner(make_camera(c), initial_s=c["reconnect_initial_s"], max_s=c["reconnect_max_s"],
                                  on_change=self._camera_changed) for c in config["more_cameras"]}}
        self.recipes = {r["number"]: r for r in config["recipes"]}
        self.store = store_for(config)
        self.recipe: ActiveRecipe | None = None
        self.endpoint = None
        self.started = asyncio.Event()  # port open, start-up recipe tried, ONLINE set
        self.cycles = 0
        self._queue: asyncio.Queue = asyncio.Queue()
        self._inspect = Worker("inspect")
        self._io = Worker("state-io")
        self._tasks: list[asyncio.Task] = []
        self._background_tasks: set[asyncio.Task] = set()  # referenced until done (asyncio keeps weak refs)
        self._latest_result: dict | None = None
        self._saved_result: dict | None = None
        self._result_pending = asyncio.Event()
        self._switch_interval = sys.getswitchinterval()
        self._behind_reported = False  # INSPECTOR_BEHIND latched for the current overrun
        from service.web.board import Board  # the web modules need the `device` extra (aiohttp, prometheus_client)
        from service.web.metrics import Metrics

        self.board = Board(config["web"]["history"])
        self.metrics = Metrics(camera_ok=lambda: self.camera.ok, heartbeat=lambda: self.image.get("HEARTBEAT"),
                               ready=lambda: Status.READY in self.image.status, error_code=lambda: self.image.get("ERROR_CODE"))
        self.web = None  # service.web.server.PageServer once started (web.enabled)
        self._command_ended = 0.0  # time.monotonic() when the last command finished

    # --- start and stop ------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop`` is set; raises ``UserError`` when the port or state folder is unusable."""
        from service.modbus.server import ModbusEndpoint, RtuSettings
        from service.modbus.tcp import TcpSettings

        try:
            self.state.prepare()
        except OSError as e:
            raise UserError(f"state.dir {self.state.path}: not writable ({e.strerror or e})") from None
        # worker threads (camera decode, inspection, state files) must not hold the GIL for the
        # default 5 ms while a Modbus request waits: hand it over every 0.5 ms (restored at stop)
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        for c in self.cameras.values():
            c.start()
        m = self.cfg["modbus"]
        rtu = RtuSettings(**m["rtu"]) if m["rtu"] else None
        self.endpoint = ModbusEndpoint(self.image, TcpSettings.from_config(m), rtu=rtu)
        try:
            await self.endpoint.start()
            await self._start_web()
            if self.store.allow_unsigned:  # said once the port is open: a start that fails says only why
                log.warning("bundles.allow_unsigned: true: bundles without a signature are accepted (a lab setting)")
            elif not self.store.trusted_keys:
                log.warning("bundles.trusted_keys is empty: every bundle will be refused as unsigned")
            if self.cfg["startup_recipe"]:
                error = await self._load_recipe(self.cfg["startup_recipe"])
                if error is not None:
                    self.image.set_error(error)
            try:  # go online with the camera's first state known (a depthai search takes a while)
                await asyncio.wait_for(self.camera.first_attempt.wait(), _CAMERA_FIRST_OPEN_S)
            except asyncio.TimeoutError:
                log.warning("camera: still opening after %.0f s; going online without it", _CAMERA_FIRST_OPEN_S)
            self.image.set_online(True)
            self._tasks = [
                asyncio.create_task(self._command_loop(), name="commands"),
                asyncio.create_task(self._heartbeat(), name="heartbeat"),
                asyncio.create_task(self._result_writer(), name="last-result"),
            ]
            if self.notifier.watchdog_interval_s:
                self._tasks.append(asyncio.create_task(self._watchdog(), name="watchdog"))
            self._save_status()
            self.started.set()
            self.notifier.ready(self._status_line())
            log.info("started: %s", self._status_line())
            await stop.wait()
        finally:
            await self._shutdown()

    async def _start_web(self) -> None:
        """The commissioning page and /metrics (``service.web.server``), when ``web.enabled``."""
        w = self.cfg["web"]
        if not w["enabled"]:
            return
        from service.web.server import PageServer

        self.web = PageServer(self, w)
        try:
            await self.web.start()
        except OSError as e:
            raise UserError(f"web {w['host']}:{w['port']}: cannot listen ({e.strerror or e})") from None
        log.info("web: the page and /metrics on http://%s:%d/%s", *self.web.address,
                 " (actions on, token required)" if w["actions"] else "")

    async def _shutdown(self) -> None:
        t0 = time.monotonic()
        self.notifier.stopping("stopping")
        self.image.set_online(False)
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.web is not None:
            await self.web.stop()
        if self.endpoint is not None:
            await self.endpoint.stop()
        await asyncio.gather(*(c.stop(timeout_s=1.0) for c in self.cameras.values()))
        try:
            if self._latest_result is not self._saved_result:
                await asyncio.wait_for(self._io.run(self.state.save_last_result, self._latest_result), 0.25)
            await asyncio.wait_for(self._io.run(self.state.save_status, self._status_doc(running=False)), 0.25)
        except (asyncio.TimeoutError, OSError) as e:
            log.warning("could not save the final state: %s", e)
        self._io.close()
        self._inspect.close()
        sys.setswitchinterval(self._switch_interval)
        if self.started.is_set():  # a start that failed (a busy port) is the caller's one-line error, nothing more
            log.info("stopped in %.0f ms after %d cycles", 1000 * (time.monotonic() - t0), self.cycles)

    # --- status for systemd, the state folder and the log ---------------------------------------
    def _status_line(self) -> str:
        addr = self.endpoint.tcp_address if self.endpoint and self.endpoint.tcp_address else ("?", 0)
        r = self.recipe
        recipe = f"recipe {r.number} ({r.bundle.part_id} v{r.bundle.version})" if r else "no recipe"
        camera = "camera ok" if self.camera.ok else f"camera fault: {self.camera.fault}"
        behind = ", inspector behind (not READY)" if self.image.ready_held else ""
        return f"modbus {addr[0]}:{addr[1]}, {recipe}, {camera}{behind}, {self.cycles} cycles"

    def _status_doc(self, *, running: bool = True) -> dict:
        r = self.recipe
        return {
            "running": running,
            "pid": os.getpid(),
            "config": self.cfg.get("source"),
            "modbus": list(self.endpoint.tcp_address) if self.endpoint and self.endpoint.tcp_address else None,
            "active_recipe": r.number if r else 0,
            "bundle": str(r.bundle.path) if r else None,
            "part": {"id": r.bundle.part_id, "version": r.bundle.version} if r else None,
            "teach_reference": r is not None and r.reference_g_T_obj is not None,
            "camera_ok": self.camera.ok,
            "camera_fault": None if self.camera.ok else self.camera.fault,
        }

    def idle(self) -> bool:
        """Online, no command queued or running, and none for ``_IDLE_QUIET_S``: the only time the page may take
        a live frame (a cell in production, triggering back to back, is never idle; one being set up is)."""
        status = self.image.status
        return (Status.ONLINE in status and Status.BUSY not in status and self._queue.empty()
                and not self._inspect.busy and time.monotonic() - self._command_ended >= _IDLE_QUIET_S)

    def device_doc(self) -> dict:
        """For the page: the status document, the config's recipes and the store's versions (file reads: off the loop)."""
        try:
            store = self.store.listing()
        except OSError as e:
            store = [{"error": str(e)}]
        recipes = [{"number": r["number"], "bundle": r["bundle"] or None, "part": r["part"] or None,
                    "min_score": r["min_score"]} for r in self.cfg["recipes"]]
        return {**self._status_doc(), "status_line": self._status_line(), "recipes": recipes, "store": store,
                "camera": {k: v for k, v in self.cfg["camera"].items() if k != "path"},
                "actions": self.cfg["web"]["actions"], "cycles": self.cycles}

    def _spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._background_tasks.add(task)
        task.add_done_callback(self._background_tasks.discard)

    def _save_status(self) -> None:
        """Queue a status.json update on the I/O thread (order kept; failures logged)."""
        self._spawn(self._background(self.state.save_status, self._status_doc()))

    async def _background(self, fn, *args):
        """Run a state-folder write on the I/O thread; a failure is logged, never raised (returns None)."""
        try:
            return await self._io.run(fn, *args)
        except OSError as e:
            log.warning("state write failed: %s", e)
        except Exception:  # a bug in a state write must not stop inspection
            log.exception("state write failed")
        return None

    def _camera_changed(self, ok: bool, message: str) -> None:
        self.image.set_camera_ok(ok and all(c.ok for c in getattr(self, "cameras", {}).values()))
        if not ok:
            self.image.set_error(ErrorCode.CAMERA_FAULT)
        if self.started.is_set():
            self.notifier.status(self._status_line())
            self._save_status()

    # --- the loops -----------------------------------------------------------------------------
    def _on_command(self, command: Command, args: dict) -> None:
        self._queue.put_nowait((command, args))  # never more than one: the handshake refuses while BUSY

    async def _command_loop(self) -> None:
        handlers = {Command.TRIGGER: self._cycle, Command.RECIPE_LOAD: self._recipe_command, Command.TEACH: self._teach}
        while True:
            command, args = await self._queue.get()
            try:
                await handlers[command](args)
            except Exception as e:  # a bug: answer the PLC anyway, so it never waits on BUSY forever
                log.exception("%s failed", command.value)
                if self.image.busy_since_ns is not None:
                    self._abort(command, args, f"{type(e).__name__}: {e}")
            finally:
                self._command_ended = time.monotonic()

    def _abort(self, command: Command, args: dict, message: str) -> None:
        if command is Command.TRIGGER:
            if self.recipe is not None:
                self.recipe.pending.clear()  # the part's earlier views go with it
            self.image.set_error(ErrorCode.INSPECTION_ERROR)
            result = InspectionResult(ResultCode.INTERNAL_ERROR, message=f"internal error: {message}")
            cycle_ms = (time.monotonic_ns() - args["trigger_ns"]) / 1e6
            result_id = self.image.publish_result(result, tag=args["tag"], cycle_ms=cycle_ms)
            self.metrics.observe(result.code, cycle_ms)
            self.board.post({**result.to_dict(), "result_id": result_id, "tag": args["tag"], "cycle_ms": cycle_ms,
                             "error_code": "inspection_error", "at": now_iso()})
        elif command is Command.RECIPE_LOAD:
            self.image.recipe_failed(ErrorCode.INSPECTION_ERROR)
        else:
            self.image.teach_failed(ErrorCode.INSPECTION_ERROR)

    async def _heartbeat(self) -> None:
        period = self.cfg["heartbeat_ms"] / 1000
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            due += period
            await asyncio.sleep(max(0.0, due - loop.time()))
            self.image.heartbeat()
            self._check_inspector()

    def _check_inspector(self) -> None:
        """While an inspection (or recipe load) runs past its timeout the PLC sees READY off, and once it is
        well past, ERROR_CODE INSPECTOR_BEHIND; both clear (READY back) when the thread returns."""
        over = self._inspect.overdue_s()
        if (over is not None) != self.image.ready_held:
            self.image.hold_ready(over is not None)
            if over is None:
                log.info("inspector: caught up, READY again")
            self.notifier.status(self._status_line())
        if over is not None and over > _BEHIND_REPORT_S and not self._behind_reported:
            log.error("inspector: a call is %.1f s past its timeout; READY withheld, the systemd watchdog is not fed", over)
            self.image.set_error(ErrorCode.INSPECTOR_BEHIND)
        self._behind_reported = over is not None and (self._behind_reported or over > _BEHIND_REPORT_S)

    def healthy(self) -> bool:
        """The command loop and heartbeat run, no inspection has overrun its timeout, and no command its timeouts."""
        if not self._tasks or any(t.done() for t in self._tasks):
            return False
        if self._inspect.overdue_s() is not None:
            return False
        since = self.image.busy_since_ns
        if since is None:
            return True
        t = self.cfg["timeouts"]
        limit_s = max(t["grab_s"] + t["inspect_s"], t["recipe_load_s"]) + _WATCHDOG_SLACK_S
        return (time.monotonic_ns() - since) / 1e9 < limit_s

    async def _watchdog(self) -> None:
        while True:
            if self.healthy():
                self.notifier.watchdog()
            await asyncio.sleep(self.notifier.watchdog_interval_s)

    # --- commands ------------------------------------------------------------------------------
    async def _grab_and_inspect(self, trigger_ns: int, reference, *, view: int | None = None) -> _Outcome:
        """Grab a frame exposed after the trigger and inspect it; every failure becomes a reject.

        ``view`` (a recipe of several views): measure that view; the final one is combined with the
        part's earlier views into the result, a non-final one comes back as ``measurement``."""
        r = self.recipe
        if r is None:
            return _Outcome(InspectionResult(ResultCode.NO_RECIPE, message="no recipe loaded"), error=ErrorCode.NO_RECIPE)
        if self._inspect.busy:  # an earlier inspection overran and still holds the thread: answer now, not after it
            message = "the inspector is still busy with an earlier frame"
            return _Outcome(InspectionResult(ResultCode.TIMEOUT, message=message), error=ErrorCode.INSPECTOR_BEHIND)
        t = self.cfg["timeouts"]
        t0 = time.perf_counter()
        runners = [self.camera] if r.cameras is None else [self.cameras[c] for c in r.cameras]
        try:  # several cameras (views at one trigger): one frame from each, grabbed together
            frames = list(await asyncio.gather(*(c.grab(after_ns=trigger_ns, timeout_s=t["grab_s"]) for c in runners)))
        except GrabTimeout as e:
            return _Outcome(InspectionResult(ResultCode.TIMEOUT, message=str(e)), error=ErrorCode.GRAB_TIMEOUT)
        except CameraError as e:
            code = ErrorCode.CAMERA_FAULT if e.lost or not all(c.ok for c in runners) else ErrorCode.BAD_FRAME
            return _Outcome(InspectionResult(ResultCode.CAMERA_FAULT, message=str(e)), error=code)
        self.image.frame_acquired()
        frame = frames[0]
        cam = r.bundle.manifest["camera"]
        for f in frames:
            if f.shape != (cam["height"], cam["width"]):
                message = f"frame {f.shape[1]}x{f.shape[0]} px, the bundle's camera is {cam['width']}x{cam['height']}"
                return _Outcome(InspectionResult(ResultCode.CAMERA_FAULT, message=message), f, ErrorCode.BAD_FRAME)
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
            return _Outcome(InspectionResult(ResultCode.TIMEOUT, message=message), frame, ErrorCode.INSPECT_TIMEOUT, timings)
        except Exception as e:  # a bug or an unusable bundle: INTERNAL_ERROR (not a missing part), the daemon goes on
            log.exception("inspection raised")
            message = f"inspection error: {type(e).__name__}: {e}"
            return _Outcome(InspectionResult(ResultCode.INTERNAL_ERROR, message=message), frame, ErrorCode.INSPECTION_ERROR, timings)
        timings["inspect"] = 1000 * (time.perf_counter() - t1)
        if view is not None and not isinstance(result, InspectionResult):  # a non-final view, measured
            return _Outcome(InspectionResult(ResultCode.ACCEPT, views=r.views), frame, None, timings, measurement=result)
        problem = _implausible(result)
        if problem:
            log.error("inspector: %s", problem)
            return _Outcome(InspectionResult(ResultCode.INTERNAL_ERROR, message=problem), frame, ErrorCode.INSPECTION_ERROR, timings)
        return _Outcome(result, frame, None, timings)

    async def _cycle(self, args: dict) -> None:
        if self.recipe is None or self.recipe.views == 1:  # between a part's views the recipe stays as it is
            await self._follow_activation()
        r = self.recipe
        if r is not None and r.views > 1 and r.cameras is None:
            await self._view_cycle(r, args)
            return
        out = await self._grab_and_inspect(args["trigger_ns"], r.reference_g_T_obj if r else None)
        self._publish(args, out, view=0 if r is None else r.views - 1)

    async def _view_cycle(self, r: ActiveRecipe, args: dict) -> None:
        """One view of a part (VIEW, in order): a non-final one ends with VIEW_DONE, the final one (or any
        failure, or a view out of order) with the part's result; the next part starts at view 0."""
        view, expected = args["view"], len(r.pending)
        if view != expected:
            r.pending.clear()
            message = (f"view {view} presented, view {expected} expected (views 0..{r.views - 1} in order); "
                       "the part is rejected, the next starts at view 0")
            log.warning("cycle: %s", message)
            out = _Outcome(InspectionResult(ResultCode.VIEW_MISSING, views=r.views, message=message),
                           error=ErrorCode.VIEW_SEQUENCE)
            self._publish(args, out, view=view)
            return
        out = await self._grab_and_inspect(args["trigger_ns"], r.reference_g_T_obj, view=view)
        if out.measurement is not None:
            r.pending.append(out.measurement)
            self.image.view_done(view)
            log.info("cycle: view %d of %d measured (%.0f ms), VIEW_DONE", view, r.views, out.timings_ms.get("inspect", 0))
            return
        r.pending.clear()
        self._publish(args, out, view=view)

    def _publish(self, args: dict, out: _Outcome, *, view: int = 0) -> None:
        """The result block for the PLC, the cycle's log line, and its state files (in the background)."""
        r = self.recipe
        if out.error is not None:
            self.image.set_error(out.error)
        cycle_ms = (time.monotonic_ns() - args["trigger_ns"]) / 1e6
        result_id = self.image.publish_result(out.result, tag=args["tag"], cycle_ms=cycle_ms, view=view)
        self.cycles += 1
        self.metrics.observe(out.result.code, cycle_ms)
        self._log_cycle(out, result_id=result_id, tag=args["tag"], cycle_ms=cycle_ms)
        doc = {
            **out.result.to_dict(),
            "result_id": result_id,
            "tag": args["tag"],
            "recipe": r.number if r else 0,
            "cycle_ms": cycle_ms,
            "daemon_timings_ms": out.timings_ms,
            "error_code": out.error.name.lower() if out.error else None,
        }
        self._spawn(self._after_cycle(doc, out))

    async def _after_cycle(self, doc: dict, out: _Outcome) -> None:
        """After a result is published: to the page at once, then on the I/O thread (off the PLC's critical
        path) its overlay, drawn and encoded once where the page or a kept reject shows it, and for a reject
        the kept frame, overlay and result."""
        doc["at"] = now_iso()
        self.board.post(doc)
        serial, inspector = self.board.serial, self.recipe.inspector if self.recipe else None
        reject = not out.result.accept and out.frame is not None
        # drawn only for someone to see it: the page (web.enabled) or a kept reject
        wanted = out.frame is not None and (self.web is not None or (reject and self.state.keep_rejected_frames))
        overlay = await self._background(self._overlay, out, inspector) if wanted else None
        self.board.set_overlay(serial, overlay)
        if reject:
            keep = functools.partial(self.state.keep_rejected, out.frame, result_id=doc["result_id"], code_name=doc["code_name"],
                                     overlay=overlay, result=doc)
            path = await self._background(keep)
            doc["rejected_image"] = str(path) if path else None
        self._latest_result = doc
        self._result_pending.set()

    @staticmethod
    def _overlay(out: _Outcome, inspector) -> bytes:
        """The overlay of one result as JPEG (``service.vision.overlay``); runs on the I/O thread."""
        return encode(draw_overlay(out.frame, out.result, inspector), ".jpg", 85)

    async def _result_writer(self) -> None:
        """Writes the newest result to last_result.json, at most once per _LAST_RESULT_PERIOD_S."""
        while True:
            await self._result_pending.wait()
            self._result_pending.clear()
            doc = self._latest_result
            await self._background(self.state.save_last_result, doc)
            self._saved_result = doc
            await asyncio.sleep(_LAST_RESULT_PERIOD_S)

    def _log_cycle(self, out: _Outcome, *, result_id: int, tag: int, cycle_ms: float) -> None:
        recipe = self.recipe.number if self.recipe else 0
        error = out.error.name.lower() if out.error else ""
        log_cycle(out.result, result_id=result_id, tag=tag, recipe=recipe, cycle_ms=cycle_ms, error=error)

    def _pointer_mtime_ns(self, part: str) -> int | None:
        try:
            return self.store.pointer(part).stat().st_mtime_ns
        except OSError:
            return None

    async def _follow_activation(self) -> None:
        """Before a trigger: if the recipe's part was activated anew, load that version (the old one serves on failure)."""
        r = self.recipe
        if r is None or not r.part or self._inspect.busy:  # a load would only queue behind a stuck inspection
            return
        mtime = self._pointer_mtime_ns(r.part)
        if mtime == r.pointer_mtime_ns:
            return
        r.pointer_mtime_ns = mtime  # a bad activation is tried once, not before every trigger
        if await self._load_recipe(r.number) is not None:
            log.warning("recipe %d: keeps serving %s v%d", r.number, r.bundle.part_id, r.bundle.version)

    async def _load_recipe(self, number: int) -> ErrorCode | None:
        """Load ``number``'s bundle and inspector; on failure the active recipe keeps serving."""
        recipe = self.recipes.get(number)
        if recipe is None:
            log.warning("recipe %d: not in the config (known: %s)", number, sorted(self.recipes) or "none")
            return ErrorCode.RECIPE_UNKNOWN
        part = recipe["part"]
        mtime = self._pointer_mtime_ns(part) if part else None  # before resolving: a later activation is seen
        path = recipe["bundle"] or part
        fallback: list[str] = []  # why the active version did not load, when the last good one serves instead
        current = self.recipe if self.recipe is not None and self.recipe.number == number else None

        def open_bundle(file):
            bundle = self.store.read(file)
            if part and bundle.part_id != part:
                raise BundleError(f"{bundle.path}: holds part '{bundle.part_id}', not '{part}'")
            return bundle, self.inspector_factory(with_min_score(bundle, recipe["min_score"]))

        def load():
            if not part:
                return open_bundle(path)
            active = self.store.active_path(part)
            try:
                loaded = open_bundle(active)
            except Exception as e:  # the last version that loaded here serves rather than none
                last = self.store.loaded_path(part)
                if last is None or last == active:
                    raise
                fallback.append(f"{active}: {e}")
                return (current.bundle, current.inspector) if current and current.bundle.path == last else open_bundle(last)
            try:
                self.store.mark_loaded(part, loaded[0].version)
            except OSError as e:
                log.warning("recipe %d: could not record %s as loaded: %s", number, active, e)
            return loaded

        try:
            bundle, inspector = await self._inspect.run(load, timeout_s=self.cfg["timeouts"]["recipe_load_s"])
            reference = await self._io.run(functools.partial(self.state.teach_reference, number, part_id=bundle.part_id))
        except UserError as e:  # a bundle that does not verify, or a part with nothing active
            log.warning("recipe %d: %s", number, e)
            return ErrorCode.BUNDLE_INVALID
        except asyncio.TimeoutError:
            log.warning("recipe %d: loading %s took longer than %s s", number, path, self.cfg["timeouts"]["recipe_load_s"])
            return ErrorCode.BUNDLE_INVALID
        except Exception as e:
            log.exception("recipe %d: the inspector could not be set up from %s", number, path)
            return ErrorCode.INSPECTION_ERROR if not isinstance(e, OSError) else ErrorCode.BUNDLE_INVALID
        views, cameras = view_count(bundle.manifest), None
        ids = [bundle.manifest["inspection_pose"]["camera_id"]] + [v["camera_id"] for v in bundle.manifest["views"] or ()]
        if len(set(ids)) > 1:
            missing = [c for c in ids if c not in self.cameras]
            if len(set(ids)) != len(ids) or missing:
                why = (f"names camera(s) {', '.join(missing)} that the config lacks (camera.id, more_cameras)" if missing
                       else f"mixes views of one camera with views of others ({ids})")
                log.warning("recipe %d: %s %s", number, bundle.path, why)
                return ErrorCode.BUNDLE_INVALID
            cameras = tuple(ids)
        self.recipe = ActiveRecipe(number, bundle, inspector, reference, part, mtime, views=views, cameras=cameras)
        self.image.set_active_recipe(number)
        self.metrics.recipe_loaded(number, bundle.part_id, bundle.version)
        self.image.set_views_expected(1 if cameras else views)  # views the PLC presents, one trigger each
        if fallback:
            log.warning("recipe %d: %s; serving v%d, the last version that loaded", number, fallback[0], bundle.version)
            self.image.set_error(ErrorCode.BUNDLE_INVALID)
        log.info("recipe %d: %s v%d from %s%s", number, bundle.part_id, bundle.version, bundle.path, ", taught reference" if reference is not None else "")
        if self.started.is_set():
            self.notifier.status(self._status_line())
            self._save_status()
        cam = bundle.manifest["camera"]
        for c in self.cameras.values():
            c.camera.frame_size = (cam["width"], cam["height"])  # file sources check headers against it
        return None

    async def _recipe_command(self, args: dict) -> None:
        log.info("recipe load: recipe %d requested by %s", args["recipe"], args["source"])
        error = await self._load_recipe(args["recipe"])
        if error is None:
            self.image.recipe_loaded(args["recipe"])
        else:
            self.image.recipe_failed(error)

    async def _teach(self, args: dict) -> None:
        """TEACH_REFERENCE: grab, inspect against the nominal grasp, store the measured pose for this recipe.

        Only an accepted part teaches: a bent pin or a pose out of range must not become the reference.
        Nor a pose farther from the bundle's nominal grasp than ``teach:`` allows: every later correction
        moves by the taught offset, so a stray or hostile teach would insert every part off.
        """
        log.info("teach: requested by %s", args["source"])
        if self.recipe is not None and self.recipe.views > 1:
            log.warning("teach: recipe %d inspects %d views; a reference is taught from one-view recipes only",
                        self.recipe.number, self.recipe.views)
            self.image.teach_failed(ErrorCode.TEACH_FAILED)
            return
        out = await self._grab_and_inspect(args["trigger_ns"], None)
        r = self.recipe
        if out.error is not None or r is None:
            code, why = out.error or ErrorCode.TEACH_FAILED, out.result.message or out.result.code.name.lower()
        else:
            code, why = teach_refusal(r.bundle, out.result, self.cfg["teach"]) or (None, "")
        if code is not None:
            log.warning("teach: no reference taught (%s)%s", why, f"; recipe {r.number} keeps its reference" if r else "")
            self.image.teach_failed(code)
            return
        m = np.asarray(out.result.g_T_obj, dtype=np.float64).reshape(4, 4)
        save = functools.partial(self.state.save_teach_reference, r.number, m, part_id=r.bundle.part_id, part_version=r.bundle.version)
        try:
            path = await self._io.run(save)
        except OSError as e:
            log.error("teach: could not store the reference: %s", e)
            self.image.teach_failed(ErrorCode.STATE_WRITE_FAILED)
            return
        r.reference_g_T_obj = m
        log.info("teach: recipe %d reference stored in %s", r.number, path)
        self.image.teach_done()
        self._save_status()


def with_min_score(bundle: Bundle, min_score: float | None) -> Bundle:
    """The bundle as the recipe uses it: its search's minimum match score replaced by the recipe's, if given."""
    if min_score is None:
        return bundle
    m = bundle.manifest
    return dataclasses.replace(bundle, manifest={**m, "search": {**m["search"], "min_score": float(min_score)}})


def teach_refusal(bundle: Bundle, result: InspectionResult, limits: dict) -> tuple[ErrorCode, str] | None:
    """Why ``result`` must not become the reference (ERROR_CODE, reason), or None: only an accepted part
    teaches, and only at most ``limits`` (the config's ``teach:``) from the bundle's nominal grasp."""
    if not result.accept or result.g_T_obj is None:
        return ErrorCode.TEACH_FAILED, result.message or result.code.name.lower()
    shift_mm, turn_deg = _offset_from_nominal(bundle, np.asarray(result.g_T_obj, dtype=np.float64).reshape(4, 4))
    if shift_mm > limits["max_offset_mm"] or abs(turn_deg) > limits["max_offset_deg"]:
        return ErrorCode.TEACH_OUT_OF_RANGE, (
            f"the part lies {shift_mm:.3f} mm and {turn_deg:.2f} deg from the nominal grasp (teach.max_offset_mm "
            f"{limits['max_offset_mm']:g}, teach.max_offset_deg {limits['max_offset_deg']:g})")
    return None


def _view_step(inspector, view: int, frame: np.ndarray, earlier: list, views: int, reference):
    """On the inspection thread: measure ``view``; a failure or the final view gives the part's result
    (``combine`` with the ``earlier`` views), a non-final view its measurement."""
    m = inspector.measure(view, frame)
    if m.problem is not None:
        return m.problem
    if view < views - 1:
        return m
    return inspector.combine(earlier + [m], reference_g_T_obj=reference)


def _offset_from_nominal(bundle: Bundle, g_T_obj: np.ndarray) -> tuple[float, float]:
    """(shift in the finger plane mm, turn about the closing axis deg) of ``g_T_obj`` from the bundle's grasp."""
    d = g_T_obj @ T.invert(np.asarray(bundle.manifest["grasp"]["g_T_obj"], dtype=np.float64))
    return math.hypot(d[0, 3], d[1, 3]), math.degrees(math.atan2(d[1, 0], d[0, 0]))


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


async def serve(config: dict, **kwargs) -> None:
    """Run a ``Daemon`` until SIGTERM or SIGINT (the entry point of ``pinspect run``)."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        await Daemon(config, **kwargs).run(stop)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)


@contextlib.asynccontextmanager
async def running(config, *, start_timeout_s: float = 60.0, stop_timeout_s: float = 10.0, **kwargs):
    """An in-process daemon, started (port open, ONLINE) and stopped on exit: for the demo and the tests.

    ``kwargs`` go to ``Daemon`` (inspector_factory, camera, notifier; the notifier defaults to none).
    """
    kwargs.setdefault("notifier", Notifier(environ={}))
    daemon = Daemon(config, **kwargs)
    stop = asyncio.Event()
    task = asyncio.create_task(daemon.run(stop))
    started = asyncio.create_task(daemon.started.wait())
    await asyncio.wait({task, started}, timeout=start_timeout_s, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        started.cancel()
        task.result()  # raises the start-up error
    try:
        if not daemon.started.is_set():
            started.cancel()
            raise UserError(f"daemon did not come online within {start_timeout_s:g} s")
        yield daemon
    finally:
        stop.set()
        await asyncio.wait_for(task, stop_timeout_s)
