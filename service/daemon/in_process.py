"""A daemon inside the caller's own asyncio loop, started and stopped around a block: for the demo
(``setup_tools.demo``) and the tests (``tests/daemon_support.py``), never the device's service."""

from __future__ import annotations

import asyncio
import contextlib

from service.core.errors import UserError
from service.daemon.app import Daemon
from service.daemon.systemd_notify import Notifier


@contextlib.asynccontextmanager
async def running(config, *, start_timeout_s: float = 60.0, stop_timeout_s: float = 10.0, **kwargs):
    """An in-process daemon, started (port open, ONLINE) and stopped on exit.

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
