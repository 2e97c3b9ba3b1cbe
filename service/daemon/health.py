"""The daemon's health loops: the HEARTBEAT register, READY withheld while an inspection overruns, the
systemd watchdog fed only while the daemon can answer, and a log line when the kernels' form changes (once
compiled, the LLVM library's pages are handed back: ``service.daemon.memory``)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Callable

from service.daemon import memory
from service.daemon.status import kernels_line
from service.daemon.systemd_notify import Notifier
from service.daemon.worker import Worker
from service.modbus.handshake import RegisterImage
from service.modbus.registers import ErrorCode
from service.vision import kernels

log = logging.getLogger("pinspect")

_WATCHDOG_SLACK_S = 2.0  # a command may run this much past its own timeouts before the watchdog stops
_BEHIND_REPORT_S = 1.0  # an inspection this far past its timeout latches ERROR_CODE INSPECTOR_BEHIND


class Health:
    """``heartbeat()`` and ``watchdog()`` run as the daemon's tasks; ``healthy(tasks)`` decides the watchdog.

    ``changed()`` is called when what the status line says changed (READY withheld or back, the kernels'
    form): the daemon tells systemd and rewrites status.json.
    """

    def __init__(self, *, image: RegisterImage, worker: Worker, notifier: Notifier, config: dict,
                 status_line: Callable[[], str], changed: Callable[[], None]):
        self.image, self._inspect, self.notifier = image, worker, notifier
        self.period_s = config["heartbeat_ms"] / 1000
        self.timeouts = config["timeouts"]
        self._status_line, self._changed = status_line, changed
        self._behind_reported = False  # INSPECTOR_BEHIND latched for the current overrun
        self._kernels: dict | None = None  # kernels.status() as the status line last said it

    async def heartbeat(self) -> None:
        self._kernels = kernels.status()  # as the start's status line says it
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            due += self.period_s
            await asyncio.sleep(max(0.0, due - loop.time()))
            self.image.heartbeat()
            self._check_inspector()
            self._check_kernels()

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

    def _check_kernels(self) -> None:
        """The compiled kernels come ready (or fail) in the background after a recipe loads: say so once."""
        now = kernels.status()
        if now == self._kernels:
            return
        self._kernels = now
        (log.warning if now["state"] == "failed" else log.info)("%s", kernels_line(now))
        self._changed()
        if now["state"] == "ready":
            asyncio.get_running_loop().run_in_executor(None, _release_llvm)

    def healthy(self, tasks: list[asyncio.Task]) -> bool:
        """``tasks`` (the command loop, heartbeat ...) run, no inspection has overrun its timeout, and no
        command its timeouts."""
        if not tasks or any(t.done() for t in tasks):
            return False
        if self._inspect.overdue_s() is not None:
            return False
        since = self.image.busy_since_ns
        if since is None:
            return True
        t = self.timeouts
        limit_s = max(t["grab_s"] + t["inspect_s"], t["recipe_load_s"]) + _WATCHDOG_SLACK_S
        return (time.monotonic_ns() - since) / 1e9 < limit_s

    async def watchdog(self, healthy: Callable[[], bool]) -> None:
        while True:
            if healthy():
                self.notifier.watchdog()
            await asyncio.sleep(self.notifier.watchdog_interval_s)


def _release_llvm() -> None:
    """LLVM's pages go once the kernels are loaded (``service.daemon.memory``): ~95 MB of the daemon's RSS."""
    try:
        released = memory.release_library_pages()
    except OSError as e:  # /proc not readable (a sandbox): the pages stay, as without this
        log.info("memory: LLVM's library pages kept: %s", e)
        return
    if released is not None:
        log.info("memory: %d MiB of LLVM's library pages handed back after the kernels loaded (RSS %d MiB)",
                 released // 1024, memory.rss_kib()["VmRSS"] // 1024)
