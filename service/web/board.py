"""What the page shows of the results: the last one with its overlay, the last N, counts by code.

The daemon posts each result once it is published (``post``, on the loop thread) and its overlay
when the I/O thread has drawn and encoded it (``set_overlay``); the JSON the page polls is
serialised at each change, so a page request only hands out bytes and never touches the
inspection.  ``wait_newer`` is the page's long poll: it returns as soon as the board changes.
"""

from __future__ import annotations

import asyncio
from collections import Counter, deque

from service.daemon.state import dumps
from service.vision.result import ResultCode

ROW_KEYS = ("result_id", "tag", "recipe", "code", "code_name", "accept",
            "correction_dx_mm", "correction_dy_mm", "correction_dtheta_deg", "match_score",
            "worst_pin_score", "failed_pins", "cycle_ms", "error_code", "message", "at")


class Board:
    def __init__(self, history: int):
        self.rows: deque = deque(maxlen=history)
        self.counts: Counter = Counter({c.name.lower(): 0 for c in ResultCode})
        self.last: dict | None = None
        self.overlay_jpeg: bytes | None = None  # the last result's overlay, encoded once (None until drawn)
        self.serial = 0  # +1 per result (RESULT_ID wraps at 65536; this does not)
        self.version = 0  # +1 per change: a result, then its overlay
        self.json = self._encode()
        self._changed = asyncio.Event()

    def post(self, doc: dict) -> None:
        """A published result: the table rows at once, its overlay follows (``set_overlay``)."""
        self.serial += 1
        self.last, self.overlay_jpeg = doc, None
        self.rows.appendleft({k: doc.get(k) for k in ROW_KEYS})
        self.counts[doc["code_name"]] += 1
        self._changed_now()

    def set_overlay(self, serial: int, jpeg: bytes | None) -> None:
        """The overlay of result ``serial``, if it is still the last one."""
        if serial == self.serial and jpeg is not None:
            self.overlay_jpeg = jpeg
            self._changed_now()

    def _changed_now(self) -> None:
        self.version += 1
        self.json = self._encode()
        self.wake()
        self._changed = asyncio.Event()

    def wake(self) -> None:
        """Answer every waiting long poll now (the daemon is stopping)."""
        self._changed.set()

    def _encode(self) -> bytes:
        doc = {"version": self.version, "serial": self.serial, "last": self.last, "has_overlay": self.overlay_jpeg is not None,
               "history": list(self.rows), "counts": dict(self.counts)}
        return dumps(doc).encode()

    async def wait_newer(self, version: int, timeout_s: float) -> None:
        """Return once the board changed after ``version``, or after ``timeout_s``."""
        if self.version != version:
            return
        try:
            await asyncio.wait_for(self._changed.wait(), timeout_s)
        except asyncio.TimeoutError:
            pass
