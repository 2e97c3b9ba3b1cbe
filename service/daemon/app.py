"""The daemon (``pinspect run``): the whole start and stop order and the command loop.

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
on the loop.  Each has its module: a trigger ``service.daemon.cycle``, a recipe load
``service.daemon.recipes``, a teach ``service.daemon.teach``; the heartbeat and watchdog
``service.daemon.health``; what the daemon says about itself ``service.daemon.status``.
The inspection itself is ``inspector_factory(bundle).inspect(...)`` and returns a frozen
``InspectionResult``; nothing here but ``service.modbus.server`` touches pymodbus.  A recipe naming a
``part`` follows the bundle store's active version (``service.bundle.store``): the pointer's mtime is
checked before each trigger and a new activation loaded then, so no restart is needed; if it fails to
load the old one keeps serving.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import signal
import sys
import time
from typing import Any, Callable

from service.bundle.archive import Bundle
from service.bundle.contract import view_count
from service.bundle.store import store_for
from service.cameras import Camera, make_camera
from service.cameras.runner import CameraRunner
from service.core.errors import UserError
from service.daemon import capture, memory, status
from service.daemon.cycle import Cycle
from service.daemon.health import Health
from service.daemon.recipes import ActiveRecipe, RecipeBook
from service.daemon.state import StateDir
from service.daemon.systemd_notify import Notifier
from service.daemon.teach import teach_from_gripper
from service.daemon.worker import Worker
from service.modbus.handshake import Command, RegisterImage
from service.modbus.registers import ErrorCode, Status

log = logging.getLogger("pinspect")

_CAMERA_FIRST_OPEN_S = 15.0  # longest wait for the camera's first open before going online anyway
_SWITCH_INTERVAL_S = 0.0005  # GIL hand-over while the daemon runs (Python's default is 5 ms)
_LAST_RESULT_PERIOD_S = 1.0  # last_result.json is rewritten at most this often (flash wear), the newest wins
_SETTLE_S = 5.0  # at most this long for the last cycle's background work before a recipe is loaded
_IDLE_QUIET_S = 0.5  # the page's live view takes a frame only this long after the last command ended


def default_inspector_factory(bundle: Bundle):
    """``service.vision.pipeline.Inspector(bundle)`` (a bundle of several views: ``multi_view.MultiViewInspector``),
    imported only when a recipe loads; the matcher's compiled kernels warm up in the background once it is built
    (triggers before are served by their numpy form): numba's import and the bundle's build do not add up to
    one peak of the daemon's memory, nor LLVM's pages touched by numba's import and by the kernels' load
    (``memory.import_numba_lean``, at the first recipe: ~1 s of the start)."""
    from service.vision import kernels

    with memory.freed_at_once():  # the build's temporaries leave nothing behind in the heap
        if view_count(bundle.manifest) > 1:
            from service.vision.multi_view import MultiViewInspector

            inspector = MultiViewInspector(bundle)
        else:
            from service.vision.pipeline import Inspector

            inspector = Inspector(bundle)
    if kernels.status()["state"] == "unavailable" and "numba" not in sys.modules:  # the first recipe's load
        released = memory.import_numba_lean()
        if released is not None:
            log.info("memory: %d MiB of LLVM's library pages handed back after numba's import", released // 1024)
    kernels.start_warm_up()
    return inspector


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
        self.store = store_for(config)
        self.recipe: ActiveRecipe | None = None
        self.endpoint = None
        self.started = asyncio.Event()  # port open, start-up recipe tried, ONLINE set
        self._queue: asyncio.Queue = asyncio.Queue()
        self._inspect = Worker("inspect")
        self._io = Worker("state-io")
        self.recipes = RecipeBook(config, self.store, inspector_factory=inspector_factory, worker=self._inspect,
                                  io=self._io, state=self.state, camera_ids=self.cameras)
        self._tasks: list[asyncio.Task] = []
        self._background_tasks: set[asyncio.Task] = set()  # referenced until done (asyncio keeps weak refs)
        self._latest_result: dict | None = None
        self._saved_result: dict | None = None
        self._result_pending = asyncio.Event()
        self._switch_interval = sys.getswitchinterval()
        self.capture = capture.Capture(self.state.path, spawn=self._spawn)
        from service.web.board import Board  # the web modules need the `device` extra (aiohttp, prometheus_client)
        from service.web.metrics import Metrics

        self.board = Board(config["web"]["history"])
        self.metrics = Metrics(camera_ok=lambda: self.camera.ok, heartbeat=lambda: self.image.get("HEARTBEAT"),
                               ready=lambda: Status.READY in self.image.status, error_code=lambda: self.image.get("ERROR_CODE"))
        self.web = None  # service.web.server.PageServer once started (web.enabled)
        self._command_ended = 0.0  # time.monotonic() when the last command finished
        self.cycle = Cycle(image=self.image, camera=self.camera, cameras=self.cameras, worker=self._inspect,
                           timeouts=config["timeouts"], metrics=self.metrics, board=self.board, state=self.state,
                           background=self._background, spawn=self._spawn, overlay_shown=lambda: self.web is not None,
                           on_result=self._result_ready, capture=self.capture)
        self.health = Health(image=self.image, worker=self._inspect, notifier=self.notifier, config=config,
                             status_line=self._status_line, changed=self._status_changed)

    @property
    def cycles(self) -> int:
        """Results published since the start."""
        return self.cycle.count

    # --- start and stop ------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop`` is set; raises ``UserError`` when the port or state folder is unusable."""
        from service.modbus.server import ModbusEndpoint, RtuSettings
        from service.modbus.tcp import BACKLOG, TcpSettings

        try:
            self.state.prepare()
        except OSError as e:
            raise UserError(f"state.dir {self.state.path}: not writable ({e.strerror or e})") from None
        # worker threads (camera decode, inspection, state files) must not hold the GIL for the
        # default 5 ms while a Modbus request waits: hand it over every 0.5 ms (restored at stop)
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        m = self.cfg["modbus"]
        rtu = RtuSettings(**m["rtu"]) if m["rtu"] else None
        w = self.cfg["web"]
        page_fds = w["max_connections"] + BACKLOG if w["enabled"] else 0
        self.endpoint = ModbusEndpoint(self.image, TcpSettings.from_config(m, other_fds=page_fds), rtu=rtu)
        try:
            await self.endpoint.start()
            await self._start_web()
            for c in self.cameras.values():  # after the ports: a start that fails on a port says only why
                c.start()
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
                asyncio.create_task(self.health.heartbeat(), name="heartbeat"),
                asyncio.create_task(self._result_writer(), name="last-result"),
                asyncio.create_task(self._capture_requests(), name="capture-requests"),
            ]
            if self.notifier.watchdog_interval_s:
                self._tasks.append(asyncio.create_task(self.health.watchdog(self.healthy), name="watchdog"))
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
        await self.capture.stop()
        try:
            if self._latest_result is not self._saved_result:
                await asyncio.wait_for(self._io.run(self.state.save_last_result, self._latest_result), 0.25)
            await asyncio.wait_for(self._io.run(self.state.save_status, status.status_doc(self, running=False)), 0.25)
        except (asyncio.TimeoutError, OSError) as e:
            log.warning("could not save the final state: %s", e)
        self._io.close()
        self._inspect.close()
        sys.setswitchinterval(self._switch_interval)
        if self.started.is_set():  # a start that failed (a busy port) is the caller's one-line error, nothing more
            log.info("stopped in %.0f ms after %d cycles", 1000 * (time.monotonic() - t0), self.cycles)

    # --- status, health and the page -----------------------------------------------------------
    def _status_line(self) -> str:
        return status.status_line(self)

    def _status_changed(self) -> None:
        self.notifier.status(self._status_line())
        self._save_status()

    def healthy(self) -> bool:
        """The command loop and heartbeat run, no inspection has overrun its timeout, and no command its timeouts."""
        return self.health.healthy(self._tasks)

    def idle(self) -> bool:
        """Online, no command queued or running, and none for ``_IDLE_QUIET_S``: the only time the page may take
        a live frame (a cell in production, triggering back to back, is never idle; one being set up is)."""
        s = self.image.status
        return (Status.ONLINE in s and Status.BUSY not in s and self._queue.empty()
                and not self._inspect.busy and time.monotonic() - self._command_ended >= _IDLE_QUIET_S)

    def device_doc(self) -> dict:
        """For the page (``service.daemon.status.device_doc``; file reads: off the loop)."""
        return status.device_doc(self)

    def _spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._background_tasks.add(task)
        task.add_done_callback(self._background_tasks.discard)

    def _save_status(self) -> None:
        """Queue a status.json update on the I/O thread (order kept; failures logged)."""
        self._spawn(self._background(self.state.save_status, status.status_doc(self)))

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
            self._status_changed()

    def _result_ready(self, doc: dict) -> None:
        """A published result's document, for last_result.json (``_result_writer``)."""
        self._latest_result = doc
        self._result_pending.set()

    async def _result_writer(self) -> None:
        """Writes the newest result to last_result.json, at most once per _LAST_RESULT_PERIOD_S."""
        while True:
            await self._result_pending.wait()
            self._result_pending.clear()
            doc = self._latest_result
            await self._background(self.state.save_last_result, doc)
            self._saved_result = doc
            await asyncio.sleep(_LAST_RESULT_PERIOD_S)

    # --- capture (service.daemon.capture) -------------------------------------------------------
    async def start_capture(self, folder, frames: int, *, source: str, request_id: str = "") -> dict:
        """The next ``frames`` triggers' frames into ``folder``; ``CaptureError`` (one line) when it cannot."""
        return await self.capture.start(folder, frames, recipe=self.recipe, source=source, request_id=request_id)

    async def _capture_requests(self) -> None:
        """Takes ``pinspect capture``'s request file from the state folder (it reads the answer in capture.json)."""
        while True:
            await asyncio.sleep(capture.REQUEST_POLL_S)
            request = await self._background(capture.take_request, self.state.path)
            if request is None:
                continue
            try:
                await self.start_capture(request["dir"], request["frames"], source="pinspect capture",
                                         request_id=request["id"])
            except capture.CaptureError:
                pass  # logged and written to capture.json for the command line
            except Exception:  # a bug must not end the requests' task (nor the daemon's health)
                log.exception("capture: the request %s failed", request)

    # --- commands ------------------------------------------------------------------------------
    def _on_command(self, command: Command, args: dict) -> None:
        self._queue.put_nowait((command, args))  # never more than one: the handshake refuses while BUSY

    async def _command_loop(self) -> None:
        handlers = {Command.TRIGGER: self._trigger, Command.RECIPE_LOAD: self._recipe_command, Command.TEACH: self._teach}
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
            self.cycle.abort(self.recipe, args, message)
        elif command is Command.RECIPE_LOAD:
            self.image.recipe_failed(ErrorCode.INSPECTION_ERROR)
        else:
            self.image.teach_failed(ErrorCode.INSPECTION_ERROR)

    async def _trigger(self, args: dict) -> None:
        r = self.recipe
        # a new activation of the recipe's part is loaded first (not between a part's views, nor while a
        # stuck inspection holds the thread: the load would only queue behind it)
        if (r is not None and r.views == 1 and not self._inspect.busy and self.recipes.activation_changed(r)
                and await self._load_recipe(r.number) is not None):
            log.warning("recipe %d: keeps serving %s v%d", r.number, r.bundle.part_id, r.bundle.version)
        await self.cycle.trigger(self.recipe, args)

    async def _load_recipe(self, number: int) -> ErrorCode | None:
        """Load ``number``'s bundle and inspector (``RecipeBook.load``); on failure the active recipe keeps serving.

        The last cycle's work after its result (its overlay, drawn with the serving inspector) ends first: the
        serving inspector is let go before the new one is built, and that work held it (two alive at once,
        caught by a test in a clean clone's CI run)."""
        pending = list(self._background_tasks)
        if pending:
            await asyncio.wait(pending, timeout=_SETTLE_S)
        loaded = await self.recipes.load(number, self.recipe)
        if isinstance(loaded, ErrorCode):
            return loaded
        self.recipe = r = loaded
        self.image.set_active_recipe(number)
        self.metrics.recipe_loaded(number, r.bundle.part_id, r.bundle.version)
        self.image.set_views_expected(1 if r.cameras else r.views)  # views the PLC presents, one trigger each
        if r.fallback:
            log.warning("recipe %d: %s; serving v%d, the last version that loaded", number, r.fallback, r.bundle.version)
            self.image.set_error(ErrorCode.BUNDLE_INVALID)
        log.info("recipe %d: %s v%d from %s%s", number, r.bundle.part_id, r.bundle.version, r.bundle.path,
                 ", taught reference" if r.reference_g_T_obj is not None else "")
        if self.started.is_set():
            self._status_changed()
        sizes = r.camera_sizes(self.cfg["camera"]["id"])
        for camera_id, c in self.cameras.items():
            c.camera.frame_size = sizes.get(camera_id)  # each camera's own view size: file sources check headers
        return None

    async def _recipe_command(self, args: dict) -> None:
        log.info("recipe load: recipe %d requested by %s", args["recipe"], args["source"])
        error = await self._load_recipe(args["recipe"])
        if error is None:
            self.image.recipe_loaded(args["recipe"])
        else:
            self.image.recipe_failed(error)

    async def _teach(self, args: dict) -> None:
        """TEACH_REFERENCE (``service.daemon.teach``): the part in the gripper now becomes the recipe's reference."""
        log.info("teach: requested by %s", args["source"])
        r = self.recipe
        grab = functools.partial(self.cycle.grab_and_inspect, r, args["trigger_ns"], None)
        if await teach_from_gripper(r, grab, image=self.image, state=self.state, io=self._io, limits=self.cfg["teach"],
                                    source=args["source"]):
            self._save_status()


async def serve(config: dict, **kwargs) -> None:
    """Run a ``Daemon`` until SIGTERM or SIGINT (the entry point of ``pinspect run``); its process at two malloc
    arenas (``service.daemon.memory``)."""
    memory.limit_malloc_arenas()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        await Daemon(config, **kwargs).run(stop)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
