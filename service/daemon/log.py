"""The daemon's logging: journald with structured fields under systemd, plain text otherwise.

One line per inspection cycle (``pinspect.cycle``) carries its values twice: as
``key=value`` text for a person reading ``journalctl`` or stderr, and as journald
fields (``PINSPECT_CODE``, ``PINSPECT_DX_MM``, ...) for queries such as
``journalctl -u pinspect PINSPECT_CODE=pin_defect``.  Repeated pymodbus messages
(a PLC that keeps failing to connect, RTU garbage) are let through once a minute per call
site; the TCP server's own protocol events are rate-limited in ``service.modbus.events``.
"""

from __future__ import annotations

import logging
import os
import time

from service.vision.result import InspectionResult

cycle_log = logging.getLogger("pinspect.cycle")


def log_cycle(result: InspectionResult, *, result_id: int, tag: int, recipe: int, cycle_ms: float, error: str) -> None:
    """One line for one published result; ``cycle_ms``: trigger -> result; ``error``: the ERROR_CODE name or ''."""
    fields = {
        "PINSPECT_RESULT_ID": result_id,
        "PINSPECT_TAG": tag,
        "PINSPECT_RECIPE": recipe,
        "PINSPECT_CODE": result.code.name.lower(),
        "PINSPECT_ACCEPT": int(result.accept),
        "PINSPECT_DX_MM": f"{result.correction_dx_mm:.4f}",
        "PINSPECT_DY_MM": f"{result.correction_dy_mm:.4f}",
        "PINSPECT_DTHETA_DEG": f"{result.correction_dtheta_deg:.4f}",
        "PINSPECT_MATCH_SCORE": f"{result.match_score:.3f}",
        "PINSPECT_FAILED_PINS": ",".join(map(str, result.failed_pins)),
        "PINSPECT_CYCLE_MS": f"{cycle_ms:.1f}",
        "PINSPECT_ERROR": error,
    }
    text = " ".join(f"{k[len('PINSPECT_'):].lower()}={v}" for k, v in fields.items())
    message = f" message={result.message!r}" if result.message else ""
    cycle_log.info("cycle %s%s", text, message, extra=fields)


def configure_logging(level: int = logging.INFO) -> logging.Handler:
    """journald (structured fields) when started by systemd and systemd-python is there, else stderr text.

    Returns the handler added to the root logger (remove it when the daemon has stopped).
    """
    root = logging.getLogger()
    root.setLevel(level)
    handler: logging.Handler | None = None
    if os.environ.get("JOURNAL_STREAM") or os.environ.get("INVOCATION_ID"):
        try:
            from systemd.journal import JournalHandler

            handler = JournalHandler(SYSLOG_IDENTIFIER="pinspect")
        except ImportError:
            handler = None
    if handler is None:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    pymodbus_log = logging.getLogger("pymodbus.logging")  # pymodbus logs through this one
    if not any(isinstance(f, _RepeatFilter) for f in pymodbus_log.filters):
        pymodbus_log.addFilter(_RepeatFilter())
    return handler


class _RepeatFilter(logging.Filter):
    """pymodbus (the RTU server, the PLC client): each call site once a minute, its first line only.

    Keyed on where the message was logged, not its text: pymodbus formats the data
    into the text (a hex dump per garbage frame) and appends the last frames to
    errors, so keying on text let every frame through (issue 20: 107 KB of garbage
    became 689 KB of log).  The next line let through says how many were held back.
    """

    def __init__(self, period_s: float = 60.0):
        super().__init__()
        self._last: dict[tuple, float] = {}
        self._held: dict[tuple, int] = {}
        self._period_s = period_s

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.pathname, record.lineno)
        now = time.monotonic()
        if now - self._last.get(key, -self._period_s) < self._period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return False
        self._last[key] = now
        held = self._held.pop(key, 0)
        record.msg = record.getMessage().split("\n", 1)[0] + (f" ({held} more like it held back)" if held else "")
        record.args = ()
        return True
