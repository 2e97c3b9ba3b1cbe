"""The daemon's state directory: teach references, what is running, the last result, rejected frames.

Layout (``state.dir`` in the config, default ``/var/lib/pinspect``)::

    teach/recipe-<N>.json   taught in-hand pose g_T_obj (4x4, mm) per recipe; survives restarts
    status.json             the running daemon: pid, start time, active recipe and bundle, camera state
    last_result.json        the last cycle's result (code, dx/dy/dθ, pins, timings)
    capture.json            the latest capture's state (service.daemon.capture); capture_request.json its request
    rejected/<time>-r<RESULT_ID>-<code>.png           the frame of a rejected part (lossless, 8/16-bit)
    rejected/<time>-r<RESULT_ID>-<code>.overlay.jpg   what the device saw on it (service.vision.overlay)
    rejected/<time>-r<RESULT_ID>-<code>.json          the result (code, correction, pins, timings)
                                                      kept by default, newest first, capped in count and MB

Every file is written atomically (temp file in the same folder, then rename),
so a reader or a power cut sees the old or the new file, never half of one.
Teach references are also fsync'ed: losing one silently would move every
later insertion.  ``pinspect status`` reads this folder without the daemon.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from service.core.atomic_file import atomic_write

TEACH = "teach"
REJECTED = "rejected"
STATUS = "status.json"
LAST_RESULT = "last_result.json"
CAPTURE = "capture.json"
OVERLAY_SUFFIX = ".overlay.jpg"


def jsonable(value):
    """numpy scalars and arrays (from an inspector's scores and timings) as plain JSON values."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dumps(doc) -> str:
    """JSON text of a result or status document (numpy values as plain ones): the state files, the page."""
    return json.dumps(doc, default=jsonable)


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


class StateDir:
    """The state folder; ``max_files`` / ``max_mb`` cap the rejected frames (newest kept)."""

    def __init__(self, path: str | Path, *, keep_rejected: bool = True, max_files: int = 200, max_mb: float = 500.0):
        self.path = Path(path)
        self.keep_rejected_frames = keep_rejected
        self.max_files, self.max_bytes = max_files, int(max_mb * 2**20)

    def prepare(self) -> None:
        """Create the folders and drop temp files a crash left behind; raises OSError if not writable."""
        for sub in (TEACH, REJECTED):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        for tmp in [*self.path.glob(".*.tmp"), *self.path.glob("*/.*.tmp")]:
            tmp.unlink(missing_ok=True)

    # --- teach references ----------------------------------------------------------------------
    def _teach_file(self, recipe: int) -> Path:
        return self.path / TEACH / f"recipe-{recipe}.json"

    def save_teach_reference(self, recipe: int, g_T_obj, *, part_id: str, part_version: int) -> Path:
        """Persist the measured in-hand pose (4x4 or 16 floats row-major, mm) as the recipe's reference."""
        m = np.asarray(g_T_obj, dtype=np.float64).reshape(4, 4)
        doc = {
            "recipe": recipe,
            "part_id": part_id,
            "part_version": part_version,
            "taught_at": now_iso(),
            "g_T_obj": m.tolist(),
        }
        path = self._teach_file(recipe)
        atomic_write(path, json.dumps(doc, indent=1).encode(), durable=True)
        return path

    def teach_reference(self, recipe: int, *, part_id: str) -> np.ndarray | None:
        """The taught 4x4 ``g_T_obj`` for ``recipe``, or None (never taught, or taught for another part)."""
        doc = _read_json(self._teach_file(recipe))
        if not doc or doc.get("part_id") != part_id:
            return None
        m = np.asarray(doc["g_T_obj"], dtype=np.float64)
        return m if m.shape == (4, 4) and np.all(np.isfinite(m)) else None

    # --- running state -------------------------------------------------------------------------
    def save_status(self, status: dict) -> None:
        atomic_write(self.path / STATUS, dumps({**status, "updated_at": now_iso()}).encode(), durable=False)

    def save_last_result(self, result: dict) -> None:
        atomic_write(self.path / LAST_RESULT, dumps({**result, "at": now_iso()}).encode(), durable=False)

    # --- rejected parts --------------------------------------------------------------------------
    def keep_rejected(self, image: np.ndarray, *, result_id: int, code_name: str, overlay: bytes | None = None,
                      result: dict | None = None) -> Path | None:
        """Keep a reject: its frame as PNG, the overlay (JPEG bytes) and the result as JSON, sharing one
        name; prune the oldest to the cap.  Returns the frame's path; None when disabled."""
        if not self.keep_rejected_frames:
            return None
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%f")
        path = self.path / REJECTED / f"{stamp}-r{result_id:05d}-{code_name}.png"
        ok, png = cv2.imencode(".png", image)
        if not ok:
            raise OSError(f"{path}: PNG encoding failed")
        if overlay is not None:
            atomic_write(path.with_suffix(OVERLAY_SUFFIX), overlay, durable=False)
        if result is not None:
            atomic_write(path.with_suffix(".json"), dumps({**result, "image": path.name}).encode(), durable=False)
        atomic_write(path, png.tobytes(), durable=False)  # last: a frame listed has its companions
        self._prune()
        return path

    def _rejected_files(self) -> list[Path]:
        return sorted(p for p in (self.path / REJECTED).glob("*.png"))

    @staticmethod
    def _companions(frame: Path) -> list[Path]:
        return [frame, frame.with_suffix(OVERLAY_SUFFIX), frame.with_suffix(".json")]

    def _prune(self) -> None:
        files = self._rejected_files()
        sizes = [sum(c.stat().st_size for c in self._companions(p) if c.exists()) for p in files]
        total = sum(sizes)
        for p, size in zip(files, sizes):
            if len(files) <= self.max_files and total <= self.max_bytes:
                break
            for c in self._companions(p):
                c.unlink(missing_ok=True)
            files = files[1:]
            total -= size

    def last_rejected(self) -> Path | None:
        files = self._rejected_files()
        return files[-1] if files else None

    def rejected(self, limit: int) -> list[dict]:
        """The newest ``limit`` kept rejects, newest first: names of the frame and overlay, and the result."""
        out = []
        for p in reversed(self._rejected_files()[-limit:]):
            overlay = p.with_suffix(OVERLAY_SUFFIX)
            out.append({"image": p.name, "overlay": overlay.name if overlay.exists() else None,
                        "result": _read_json(p.with_suffix(".json"))})
        return out

    def rejected_file(self, name: str) -> Path | None:
        """A kept reject's file by its bare name (frame, overlay or JSON), None for any other name."""
        if (len(name) > 200 or "/" in name or "\0" in name or name.startswith(".")
                or not name.endswith((".png", OVERLAY_SUFFIX, ".json"))):
            return None  # a name this long was never written (and would be an OSError, not a miss)
        path = self.path / REJECTED / name
        return path if path.is_file() else None

    # --- for `pinspect status` -----------------------------------------------------------------
    def summary(self) -> dict:
        """What a technician asks first: is it running, which recipe, last result, last rejected frame."""
        status = _read_json(self.path / STATUS)
        if status and not (status.get("running") and _pid_alive(status.get("pid"))):
            # stopped, or gone without saying so: what it last said of its camera is not true now
            status = {**status, "running": False, "camera_ok": None, "camera_fault": None}
        teach = {}
        for f in sorted((self.path / TEACH).glob("recipe-*.json")):
            doc = _read_json(f)
            if doc:
                teach[str(doc.get("recipe"))] = {k: doc.get(k) for k in ("part_id", "part_version", "taught_at")}
        rejected = self.last_rejected() if (self.path / REJECTED).is_dir() else None
        return {
            "state_dir": str(self.path),
            "daemon": status,
            "last_result": _read_json(self.path / LAST_RESULT),
            "capture": _read_json(self.path / CAPTURE),
            "teach_references": teach,
            "last_rejected_image": str(rejected) if rejected else None,
            "rejected_images": len(self._rejected_files()) if rejected else 0,
        }


def _pid_alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
