"""The commissioning page and /metrics, served by the daemon on its own asyncio loop (aiohttp).

Routes (``web.host:web.port``, 127.0.0.1:8080 by default)::

    GET  /                  the page (plain HTML + JS from package data, no build step)
    GET  /api/results       the last result, the last N, counts by code; ?after=VERSION waits (long poll, <= 10 s)
    GET  /api/overlay.jpg   the last result's overlay (encoded once per result on the I/O thread)
    GET  /api/live.jpg      the live picture, X-Focus (variance of the Laplacian) and X-Exposure headers; a new
                            frame only while the device is idle (no command for 0.5 s), at most web.live_hz
                            frames/s for all viewers together; otherwise the last one (X-Age-Ms says how old)
    GET  /api/registers     the register map with live values
    GET  /api/device        status, recipes and the store's bundle versions, whether actions are on
    GET  /api/rejects       the kept rejects, newest first; GET /rejects/NAME one of their files
    GET  /metrics           Prometheus text format
    POST /api/action/trigger|teach|recipe   only with web.actions: true and ``Authorization: Bearer TOKEN``
    POST /api/action/capture   {"frames": N, "folder": NAME}: the next N triggers' frames into state.dir/captures/NAME
                               (``service.daemon.capture``), under the same rule

Who may connect, how many at once and how long idle: ``service.web.connections`` (the same allow-lists
as Modbus; actions only from ``modbus.write_allow`` with the token). A request error is a 4xx and one
rate-limited log line, never a traceback.

Never a stall for an inspection: handlers on the loop only hand out bytes prepared elsewhere or
decode a few registers; file reads, the live view's focus figure and JPEG run on the page's own
worker thread, one at a time, and a live frame is taken only while the device is idle
(``Daemon.idle``), never more often than ``live_hz``.
"""

from __future__ import annotations

import asyncio
import hmac
import importlib.resources
import json
import logging
import time

import cv2
import numpy as np
from aiohttp import web

from service.cameras import CameraError
from service.core.imaging import grey8
from service.daemon.capture import CaptureError, page_folder
from service.daemon.state import dumps
from service.daemon.worker import Worker
from service.modbus import registers as R
from service.modbus.events import ProtocolEvents
from service.modbus.handshake import Command
from service.modbus.register_table import rows as register_rows
from service.modbus.tcp import BACKLOG, TcpSettings
from service.vision.overlay import encode
from service.web.connections import PageConnections, RequestErrorLog, peer_address
from service.web.metrics import CONTENT_TYPE

log = logging.getLogger("pinspect.web")
LONG_POLL_S = 10.0
_LIVE_TIMEOUT_S = 1.0
_DEVICE_CACHE_S = 2.0  # the store's listing (file system) is read at most this often


def focus_figure(frame: np.ndarray) -> float:
    """Variance of the Laplacian of the 8-bit frame: larger is sharper (compare on one scene only)."""
    return float(cv2.Laplacian(grey8(frame), cv2.CV_32F).var())


def exposure_figures(frame: np.ndarray) -> dict:
    """Mean grey level (0..255) and the share of clipped pixels (%), for setting exposure and light."""
    g = grey8(frame)
    return {"mean": round(float(g.mean()), 1), "clipped_pct": round(100.0 * float((g >= 254).mean()), 2)}


class PageServer:
    """The web server of one ``Daemon`` (``service.daemon.app``); ``await start()`` / ``await stop()``."""

    def __init__(self, daemon, settings: dict):
        self.d, self.cfg = daemon, settings
        self.address: tuple[str, int] | None = None
        self._worker = Worker("page")
        self._runner: web.AppRunner | None = None
        self._live: tuple[float, bytes, dict] | None = None  # (monotonic time, JPEG, figures)
        self._live_lock = asyncio.Lock()
        self._device: tuple[float, bytes] | None = None
        self._server: asyncio.AbstractServer | None = None
        self.events = ProtocolEvents(log, prefix="web")
        modbus = TcpSettings.from_config(daemon.cfg["modbus"])
        self.connections = PageConnections(settings, write_allow=modbus.write_allow, read_allow=modbus.read_allow,
                                           events=self.events)
        app = web.Application(client_max_size=4096)  # no request here carries more than a recipe number
        app.add_routes([
            web.get("/", self._static), web.get("/page.js", self._static),
            web.get("/api/results", self._results), web.get("/api/overlay.jpg", self._overlay),
            web.get("/api/live.jpg", self._live_view), web.get("/api/registers", self._registers),
            web.get("/api/device", self._device_info), web.get("/api/rejects", self._rejects),
            web.get("/rejects/{name}", self._reject_file), web.get("/metrics", self._metrics),
            web.post("/api/action/{action}", self._action),
        ])
        self.app = app

    async def start(self) -> None:
        # a long poll still open at stop is cut, not waited for (the daemon stops within systemd's 2 s)
        self._runner = web.AppRunner(self.app, access_log=None, handle_signals=False, shutdown_timeout=0.25,
                                     logger=RequestErrorLog(self.events))
        await self._runner.setup()
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(self.connections.protocol(self._runner.server), self.cfg["host"],
                                                self.cfg["port"], reuse_address=True, backlog=BACKLOG)
        self.address = tuple(self._server.sockets[0].getsockname()[:2])
        self.connections.start()

    async def stop(self) -> None:
        self.d.board.wake()  # long polls answer now
        if self._server is not None:
            self._server.close()
        await self.connections.stop()
        if self._runner is not None:
            await self._runner.cleanup()
        self.events.close()
        self._worker.close()

    # --- read-only views ---------------------------------------------------------------------
    async def _static(self, request: web.Request) -> web.Response:
        name = request.path.lstrip("/") or "index.html"
        body = importlib.resources.files("service.web").joinpath("static", name).read_bytes()
        kind = "text/html" if name.endswith(".html") else "application/javascript"
        return web.Response(body=body, content_type=kind, charset="utf-8", headers={"Cache-Control": "no-cache"})

    async def _results(self, request: web.Request) -> web.Response:
        board = self.d.board
        after = request.query.get("after")
        if after is not None:
            try:
                await board.wait_newer(int(after), LONG_POLL_S)
            except ValueError:
                raise web.HTTPBadRequest(text="after: an integer (the version the page shows)") from None
        return web.Response(body=board.json, content_type="application/json", headers={"Cache-Control": "no-store"})

    async def _overlay(self, request: web.Request) -> web.Response:
        jpeg = self.d.board.overlay_jpeg
        if jpeg is None:
            raise web.HTTPNotFound(text="no overlay yet")
        return web.Response(body=jpeg, content_type="image/jpeg", headers={"Cache-Control": "no-store",
                                                                            "X-Serial": str(self.d.board.serial)})

    async def _live_view(self, request: web.Request) -> web.Response:
        async with self._live_lock:  # viewers together: one frame per period, the others get the same
            live = self._live
            fresh = live is not None and time.monotonic() - live[0] < 1.0 / self.cfg["live_hz"]
            if not fresh and self.d.idle():
                try:
                    frame = await self.d.camera.preview(timeout_s=_LIVE_TIMEOUT_S)
                    if self.d.idle():  # a trigger that came meanwhile has priority over the encoding
                        live = self._live = (time.monotonic(), *await self._worker.run(_live_picture, frame))
                except (CameraError, asyncio.TimeoutError) as e:
                    log.debug("live view: %s", e)
        if live is None:
            raise web.HTTPServiceUnavailable(text="no live picture yet: the device is busy or the camera not open")
        headers = {"Cache-Control": "no-store", "X-Focus": f"{live[2]['focus']:.1f}",
                   "X-Exposure": json.dumps(live[2]), "X-Age-Ms": f"{1000 * (time.monotonic() - live[0]):.0f}"}
        return web.Response(body=live[1], content_type="image/jpeg", headers=headers)

    async def _registers(self, request: web.Request) -> web.Response:
        image = self.d.image
        out = []
        for row in register_rows():
            value = image.get(row["name"])
            bits = None
            if row["name"] in ("CONTROL", "STATUS"):
                flag = R.Control if row["name"] == "CONTROL" else R.Status
                bits = [m.name for m in flag if int(value) & int(m)]
            out.append({**row, "value": value, "bits": bits})
        return web.json_response(out, dumps=dumps)

    async def _device_info(self, request: web.Request) -> web.Response:
        cached = self._device
        if cached is None or time.monotonic() - cached[0] > _DEVICE_CACHE_S:
            body = await self._worker.run(lambda: dumps(self.d.device_doc()).encode())
            cached = self._device = (time.monotonic(), body)
        return web.Response(body=cached[1], content_type="application/json", headers={"Cache-Control": "no-store"})

    async def _rejects(self, request: web.Request) -> web.Response:
        found = await self._worker.run(self.d.state.rejected, self.cfg["history"])
        return web.json_response(found, dumps=dumps)

    async def _reject_file(self, request: web.Request) -> web.StreamResponse:
        path = self.d.state.rejected_file(request.match_info["name"])
        if path is None:
            raise web.HTTPNotFound(text="no such kept reject")
        return web.FileResponse(path)

    async def _metrics(self, request: web.Request) -> web.Response:
        return web.Response(body=self.d.metrics.exposition(), headers={"Content-Type": CONTENT_TYPE})

    # --- actions -----------------------------------------------------------------------------
    def authorised(self, header: str | None) -> bool:
        """Actions on and ``Authorization: Bearer TOKEN`` matching the config's (constant-time compare)."""
        token = self.cfg["token"]
        if not self.cfg["actions"] or not token or not header or not header.startswith("Bearer "):
            return False
        return hmac.compare_digest(header[len("Bearer "):].encode(), token.encode())

    async def _action(self, request: web.Request) -> web.Response:
        if not self.cfg["actions"]:
            raise web.HTTPForbidden(text="actions are off (web.actions: false)")
        if not self.connections.may_write(peer_address((request.remote,) if request.remote else None)):
            self.events.note("web action refused", f"{request.remote}: {request.path[:80]}: not in modbus.write_allow")
            raise web.HTTPForbidden(text="actions only from modbus.write_allow")
        if not self.authorised(request.headers.get("Authorization")):
            self.events.note("web wrong token", f"{request.remote}: {request.path[:80]}: wrong or missing token")
            raise web.HTTPUnauthorized(text="wrong or missing token", headers={"WWW-Authenticate": "Bearer"})
        action = request.match_info["action"]
        source = f"web {request.remote}"
        if action == "capture":
            return await self._capture(request, source)
        commands = {"trigger": Command.TRIGGER, "teach": Command.TEACH, "recipe": Command.RECIPE_LOAD}
        if action not in commands:
            raise web.HTTPNotFound(text=f"no action {action!r} (trigger, teach, recipe, capture)")
        recipe = None
        if action == "recipe":
            try:
                recipe = int((await _json_body(request))["recipe"])
            except (ValueError, KeyError, TypeError, OverflowError):
                raise web.HTTPBadRequest(text='recipe: send {"recipe": N}') from None
        log.info("web: %s requested by %s", action, source)
        if not self.d.image.request(commands[action], source=source, recipe=recipe):
            raise web.HTTPConflict(text="the device is busy or offline")
        return web.json_response({"ok": True, "action": action})

    async def _capture(self, request: web.Request, source: str) -> web.Response:
        """The page's capture: N triggers into a folder under the state folder (never a path of the sender's)."""
        try:
            body = await _json_body(request)
            frames, folder = int(body["frames"]), page_folder(self.d.state.path, body["folder"])
        except (ValueError, KeyError, TypeError, OverflowError, CaptureError) as e:
            why = str(e) if isinstance(e, CaptureError) else 'send {"frames": N, "folder": "NAME"}'
            raise web.HTTPBadRequest(text=f"capture: {why}") from None
        try:
            doc = await self.d.start_capture(folder, frames, source=source)
        except CaptureError as e:
            raise web.HTTPConflict(text=f"capture: {e}") from None
        return web.json_response({"ok": True, "action": "capture", "capture": doc}, dumps=dumps)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a number here")


async def _json_body(request: web.Request) -> dict:
    """The request's JSON object: ValueError for bad JSON, NaN/Infinity or a number that overflows a float
    (``1e400``), TypeError for anything but an object; the callers answer 400."""
    doc = json.loads(await request.text(), parse_constant=_refuse_constant,
                     parse_float=lambda text: _finite(float(text)))
    if not isinstance(doc, dict):
        raise TypeError("not a JSON object")
    return doc


def _finite(value: float) -> float:
    if not np.isfinite(value):
        raise ValueError("a number out of range")
    return value


def _live_picture(frame: np.ndarray) -> tuple[bytes, dict]:
    """JPEG of the frame (at most 960 px wide) and its focus and exposure figures (the page's thread)."""
    figures = {"focus": round(focus_figure(frame), 1), **exposure_figures(frame)}
    g = grey8(frame)
    scale = min(1.0, 960 / g.shape[1])
    if scale < 1.0:
        g = cv2.resize(g, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return encode(g, ".jpg", 80), figures


