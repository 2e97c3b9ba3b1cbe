"""Capture: the next N triggers' frames saved as grabbed, for ``pinspect-setup commission BUNDLE IMAGES``.

Asked for by ``pinspect capture --frames N DIR`` (a request file in the state folder that the daemon
takes within ``REQUEST_POLL_S``; it answers in ``STATE_FILE``) or by the page's button (a folder under
``state.dir/captures``).  Every trigger is answered as usual: once its result is published, its frames
are handed to the capture's own writer thread, at most ``MAX_PENDING`` triggers ahead of it; a trigger
that finds the writer further behind is skipped (counted), so the cycle never waits for a disk.

DIR afterwards::

    frame_NNNN.png, frame_NNNN.viewK.png   one trigger's frames as grabbed (8/16-bit PNG, written atomically);
                                           view K of a bundle of several views, as commission and replay read them
    capture.json                           the bundle (part, version, file, sha256) and each trigger's result

Bounded: at most ``MAX_FRAMES`` triggers and ``MAX_MB`` per capture, and never below ``MIN_FREE_MB`` free on
its file system; a full disk or an unusable folder ends the capture with one line (``CaptureError``),
recorded in both json files, never a failed cycle.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import re
import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from service.core.atomic_file import atomic_write
from service.core.errors import UserError
from service.daemon.state import CAPTURE as STATE_FILE
from service.daemon.state import dumps, now_iso
from service.daemon.worker import Worker

log = logging.getLogger("pinspect")

MAX_FRAMES = 500  # triggers per capture (commissioning wants 20 to 50)
MAX_MB = 2048  # written per capture
MIN_FREE_MB = 256  # left free on the capture's file system (the state folder, the journal)
MAX_PENDING = 4  # triggers waiting for the writer; a later one is skipped rather than queued
REQUEST_FILE = "capture_request.json"  # in the state folder: {"id", "frames", "dir"} from ``pinspect capture``
CONTENTS_FILE = "capture.json"  # in DIR: bundle and per-trigger results
CAPTURES = "captures"  # the page's captures: state.dir/captures/FOLDER
REQUEST_POLL_S = 0.25
_FOLDER_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class CaptureError(UserError):
    """A capture that cannot start or go on (bad folder, full disk, a cap reached); one line."""


def page_folder(state_dir: Path, name: str) -> Path:
    """The page's capture folder ``state.dir/captures/NAME``; a NAME with a path in it is refused."""
    if not isinstance(name, str) or not _FOLDER_NAME.fullmatch(name):
        raise CaptureError(f"folder {name!r}: a plain name of letters, digits, '.', '_', '-' (at most 64)")
    return state_dir / CAPTURES / name


def take_request(state_dir: Path) -> dict | None:
    """The pending ``pinspect capture`` request, removed from the state folder (taken once), or None."""
    path = state_dir / REQUEST_FILE
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    path.unlink(missing_ok=True)
    try:
        doc = json.loads(text)
        return {"id": str(doc["id"]), "frames": int(doc["frames"]), "dir": str(doc["dir"])}
    except (ValueError, KeyError, TypeError):
        log.warning("capture: %s is not a capture request (%r); ignored", path, text[:80])
        return None


@dataclass
class _Session:
    folder: Path
    wanted: int
    request_id: str
    source: str
    bundle: dict
    started_at: str = field(default_factory=now_iso)
    state: str = "capturing"  # then done, failed or stopped
    taken: int = 0  # triggers handed to the writer (their names reserved)
    saved: int = 0
    skipped: int = 0  # writer behind, or a part whose views did not all arrive
    written_bytes: int = 0  # only the writer thread adds to it
    error: str = ""
    ended_at: str | None = None
    triggers: list = field(default_factory=list)


class Capture:
    """The daemon's capture; ``await start(...)``, ``offer(...)`` per published result, ``doc()`` for the status.

    ``spawn(coro)`` keeps a task referenced until done (``Daemon._spawn``).  The caps are attributes so a
    test can make a disk "full" without filling one.
    """

    def __init__(self, state_dir: Path, *, spawn: Callable):
        self.state_dir = Path(state_dir)
        self.max_frames, self.max_bytes, self.min_free_bytes = MAX_FRAMES, MAX_MB * 2**20, MIN_FREE_MB * 2**20
        self._spawn = spawn
        self._worker = Worker("capture")
        self._worker.submit(_lowest_priority)  # encoding takes only CPU the cycle leaves
        self._pending = 0
        self.session: _Session | None = None

    @property
    def active(self) -> bool:
        return self.session is not None and self.session.state == "capturing"

    async def start(self, folder: Path, frames: int, *, recipe, source: str, request_id: str = "") -> dict:
        """Save the next ``frames`` triggers' frames into ``folder`` (created); its status document.
        ``CaptureError`` (one line, also written to ``STATE_FILE`` for ``pinspect capture``) when it cannot."""
        try:
            s = self.session
            if self.active:
                raise CaptureError(f"a capture into {s.folder} is in progress ({s.saved} of {s.wanted} frames)")
            if not 1 <= frames <= self.max_frames:
                raise CaptureError(f"frames {frames}: must be 1..{self.max_frames}")
            if Path(folder).resolve() == self.state_dir.resolve():
                raise CaptureError(f"{folder}: the daemon's state folder itself; give the capture a folder of its own")
            if recipe is None:
                raise CaptureError("no recipe loaded: load the part's recipe first (the frames are the bundle's views)")
            sha = await self._worker.run(self._prepare, Path(folder), recipe.bundle.path)
        except CaptureError as e:
            log.warning("capture: refused (%s): %s", source, e)
            await self._worker.run(self._save_state, {"request_id": request_id, "state": "failed", "dir": str(folder),
                                                      "error": str(e), "source": source, "ended_at": now_iso()})
            raise
        b = recipe.bundle
        bundle = {"part": b.part_id, "version": b.version, "file": Path(b.path).name, "sha256": sha, "views": recipe.views}
        self.session = s = _Session(Path(folder), frames, request_id, source, bundle)
        log.info("capture: the next %d triggers' frames into %s (%s)", frames, s.folder, source)
        await self._worker.run(self._save_docs, self._snapshot(s))
        return self.doc()

    def _prepare(self, folder: Path, bundle_path) -> str:
        """On the writer thread: the folder exists, is empty of frames, writable, with room; the bundle's sha256."""
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if any(folder.glob("frame_*.png")):
                raise CaptureError(f"{folder}: holds frames already (frame_*.png); capture into an empty folder")
            atomic_write(folder / ".capture-probe", b"", durable=False)
            (folder / ".capture-probe").unlink()
            free = shutil.disk_usage(folder).free
        except OSError as e:
            raise CaptureError(f"{folder}: not a writable folder ({e.strerror or e})") from None
        if free < self.min_free_bytes:
            raise CaptureError(f"{folder}: disk full ({free / 2**20:.0f} MB free, a capture leaves "
                               f"{self.min_free_bytes / 2**20:.0f} MB)")
        with open(bundle_path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()

    def offer(self, recipe, frames: list[np.ndarray], result: dict) -> None:
        """A published result and its trigger's frames (every view; on the loop, returns at once)."""
        s = self.session
        if not self.active or s.taken >= s.wanted or not frames:
            return
        b = recipe.bundle if recipe is not None else None
        if b is None or (b.part_id, b.version) != (s.bundle["part"], s.bundle["version"]):
            now = f"{b.part_id} v{b.version}" if b else "no recipe"
            self._end(s, "failed", f"the recipe changed to {now} after {s.saved} of {s.wanted} frames "
                                   f"(captured for {s.bundle['part']} v{s.bundle['version']})")
            return
        if len(frames) != recipe.views or self._pending >= MAX_PENDING:
            s.skipped += 1  # a part with a view missing is no use to commission; a writer behind must not slow the cycle
            return
        name = f"frame_{s.taken:04d}"
        s.taken += 1
        self._pending += 1
        record = {k: result.get(k) for k in ("result_id", "tag", "code_name", "accept",
                                              "correction_dx_mm", "correction_dy_mm", "correction_dtheta_deg",
                                              "match_score", "worst_pin_score", "failed_pins", "message", "at")}
        self._spawn(self._save(s, name, list(frames), record))

    async def _save(self, s: _Session, name: str, frames: list, record: dict) -> None:
        try:
            files = await self._worker.run(self._write_frames, s, name, frames)
        except CaptureError as e:
            self._end(s, "failed", str(e))
        except Exception as e:  # a bug here must not reach the cycle
            log.exception("capture: writing %s failed", name)
            self._end(s, "failed", f"{name}: {type(e).__name__}: {e}")
        else:
            if s.state == "capturing":
                s.saved += 1
                s.triggers.append({"name": name, "files": files, **record})
                if s.saved == s.wanted:
                    self._end(s, "done", "")
                else:
                    await self._worker.run(self._save_docs, self._snapshot(s))
        finally:
            self._pending -= 1

    def _write_frames(self, s: _Session, name: str, frames: list) -> list[str]:
        """On the writer thread: each view's frame as PNG, exactly as grabbed, within the caps."""
        if s.state != "capturing":
            return []
        encoded = []
        for k, frame in enumerate(frames):
            ok, png = cv2.imencode(".png", frame)
            if not ok:
                raise CaptureError(f"{name}: PNG encoding of a {frame.dtype} {frame.shape} frame failed")
            encoded.append((f"{name}.png" if k == 0 else f"{name}.view{k}.png", png.tobytes()))
        size = sum(len(data) for _, data in encoded)
        where = f"after {s.saved} of {s.wanted} frames"
        if s.written_bytes + size > self.max_bytes:
            raise CaptureError(f"{s.folder}: the capture reached its {self.max_bytes / 2**20:.0f} MB cap {where}")
        try:
            free = shutil.disk_usage(s.folder).free
            if free - size < self.min_free_bytes:
                raise CaptureError(f"{s.folder}: disk full ({free / 2**20:.0f} MB free, a capture leaves "
                                   f"{self.min_free_bytes / 2**20:.0f} MB) {where}")
            for file, data in encoded:
                atomic_write(s.folder / file, data, durable=False)
        except OSError as e:
            raise CaptureError(f"{s.folder}: {e.strerror or e} {where}") from None
        s.written_bytes += size
        return [file for file, _ in encoded]

    def _end(self, s: _Session, state: str, error: str) -> None:
        if s.state != "capturing":
            return
        s.state, s.error, s.ended_at = state, error, now_iso()
        (log.info if state == "done" else log.warning)("capture: %s, %d of %d frames in %s%s", state, s.saved, s.wanted,
                                                       s.folder, f": {error}" if error else "")
        self._spawn(self._worker.run(self._save_docs, self._snapshot(s)))

    async def stop(self, timeout_s: float = 0.5) -> None:
        """At the daemon's stop: a capture in progress is recorded as stopped; the writer ends."""
        s = self.session
        if self.active:
            self._end(s, "stopped", f"the daemon stopped after {s.saved} of {s.wanted} frames")
            await asyncio.sleep(0)  # the spawned write of that state is queued before the barrier below
        try:
            await self._worker.run(lambda: None, timeout_s=timeout_s)  # the queued writes first
        except TimeoutError:
            log.warning("capture: the writer did not finish within %.1f s", timeout_s)
        self._worker.close()

    def doc(self) -> dict:
        """The capture's state for the page and ``pinspect status`` (no per-trigger list)."""
        s = self.session
        if s is None:
            return {"state": "idle"}
        return {"request_id": s.request_id, "state": s.state, "dir": str(s.folder), "frames_wanted": s.wanted,
                "frames_saved": s.saved, "skipped": s.skipped, "mb": round(s.written_bytes / 2**20, 1), "error": s.error,
                "source": s.source, "bundle": s.bundle, "started_at": s.started_at, "ended_at": s.ended_at}

    def _snapshot(self, s: _Session) -> dict:
        return {**self.doc(), "triggers": list(s.triggers)} if s is self.session else {}

    def _save_docs(self, snapshot: dict) -> None:
        """On the writer thread: DIR/capture.json (with the triggers) and the state folder's summary."""
        if not snapshot:
            return
        try:
            atomic_write(Path(snapshot["dir"]) / CONTENTS_FILE, dumps(snapshot).encode(), durable=False)
        except OSError as e:  # a full disk: the state folder's copy still says why
            log.warning("capture: %s/%s not written: %s", snapshot["dir"], CONTENTS_FILE, e)
        self._save_state({k: v for k, v in snapshot.items() if k != "triggers"})

    def _save_state(self, doc: dict) -> None:
        try:
            atomic_write(self.state_dir / STATE_FILE, dumps({**doc, "updated_at": now_iso()}).encode(), durable=False)
        except OSError as e:
            log.warning("capture: %s not written: %s", self.state_dir / STATE_FILE, e)



def _lowest_priority() -> None:
    """Run on the writer thread: nice 19 for this thread alone (Linux: a thread's id is a process id to setpriority)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (OSError, AttributeError) as e:  # another system: the writer runs at the daemon's priority
        log.info("capture: the writer's priority not lowered (%s)", e)
