"""What the page shows of the results: the last one with its overlay, the last N, counts by code.

The daemon posts each result once (``post``, on the loop thread, after its overlay was drawn and
encoded on the I/O thread); the JSON the page polls is serialised then, once per result, so a page
request only hands out bytes and never touches the inspection.  ``wait_newer`` is the page's long
poll: it returns as soon as a result newer than the one the page shows is posted.
"""

from __future__ import annotations

import asyncio
import json
from collections import Counter, deque

from service.daemon.state import jsonable
from service.vision.result import ResultCode

ROW_KEYS = ("result_id", "tag", "recipe", "code", "code_name", "accept", "dx_mm", "dy_mm", "dtheta_deg", "match_score",
            "worst_pin_score", "failed_pins", "cycle_ms", "error_code", "message", "at")


class Board:
    def __init__(self, history: int):
        self.rows: deque = deque(maxlen=history)
        self.counts: Counter = Counter({c.name.lower(): 0 for c in ResultCode})
        self.last: dict | None = None
        self.overlay_jpeg: bytes | None = None  # the last result's overlay, encoded once
        self.serial = 0  # +1 per post (RESULT_ID wraps at 65536; this does not)
        self.json = self._encode()
        self._changed = asyncio.Event()

    def post(self, doc: dict, overlay_jpeg: bytes | None) -> None:
        self.serial += 1
        self.last, self.overlay_jpeg = doc, overlay_jpeg
        self.rows.appendleft({k: doc.get(k) for k in ROW_KEYS})
        self.counts[doc["code_name"]] += 1
        self.json = self._encode()
        self.wake()
        self._changed = asyncio.Event()

    def wake(self) -> None:
        """Answer every waiting long poll now (the daemon is stopping)."""
        self._changed.set()

    def _encode(self) -> bytes:
        doc = {"serial": self.serial, "last": self.last, "has_overlay": self.overlay_jpeg is not None,
               "history": list(self.rows), "counts": dict(self.counts)}
        return json.dumps(doc, default=jsonable).encode()

    async def wait_newer(self, serial: int, timeout_s: float) -> None:
        """Return once a result after ``serial`` is posted, or after ``timeout_s``."""
        if self.serial != serial:
            return
        try:
            await asyncio.wait_for(self._changed.wait(), timeout_s)
        except asyncio.TimeoutError:
            pass
