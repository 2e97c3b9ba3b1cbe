"""Rate-limited log of what masters do wrong: one line per kind per interval, with a count, never a dump.

A flood of garbage, refused writes or connection attempts must not fill the
journal (issue 20: 107 KB of garbage wrote 689 KB of pymodbus dumps).  The first
event of a kind is logged at once with its details; later ones within the
interval are only counted, and when the interval ends one line says how many
there were and shows the latest.  A kind that stays quiet for a whole interval
is logged at once again the next time.
"""

from __future__ import annotations

import asyncio
import logging

REPORT_INTERVAL_S = 60.0


class ProtocolEvents:
    """``note(kind, text)`` from the asyncio loop thread; ``close()`` reports what is still counted."""

    def __init__(self, logger: logging.Logger, *, interval_s: float = REPORT_INTERVAL_S, prefix: str = "modbus"):
        self._log = logger
        self._prefix = prefix  # each line starts with it: which port's peers did this
        self.interval_s = interval_s
        self.counts: dict[str, int] = {}  # every event since start, by kind (for tests and status)
        self._pending: dict[str, tuple[int, str]] = {}  # kind -> (events since its last line, latest text)
        self._timers: dict[str, asyncio.TimerHandle] = {}

    def note(self, kind: str, text: str, *, level: int = logging.WARNING) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if kind in self._pending:
            n, _ = self._pending[kind]
            self._pending[kind] = (n + 1, text)
            return
        self._log.log(level, "%s: %s", self._prefix, text, extra={"PINSPECT_MODBUS_EVENT": kind})
        self._pending[kind] = (0, text)
        self._schedule(kind, level)

    def _schedule(self, kind: str, level: int) -> None:
        loop = asyncio.get_running_loop()
        self._timers[kind] = loop.call_later(self.interval_s, self._report, kind, level)

    def _report(self, kind: str, level: int) -> None:
        n, latest = self._pending.pop(kind)
        self._timers.pop(kind, None)
        if n:  # still happening: report the count and keep the window closed for another interval
            self._log.log(level, "%s: %d more %s events in %g s, latest: %s", self._prefix, n, kind, self.interval_s, latest,
                          extra={"PINSPECT_MODBUS_EVENT": kind})
            self._pending[kind] = (0, latest)
            self._schedule(kind, level)

    def close(self) -> None:
        for timer in self._timers.values():
            timer.cancel()
        for kind, (n, latest) in self._pending.items():
            if n:
                self._log.warning("%s: %d more %s events, latest: %s", self._prefix, n, kind, latest, extra={"PINSPECT_MODBUS_EVENT": kind})
        self._timers.clear()
        self._pending.clear()
