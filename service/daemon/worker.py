"""A one-thread worker for blocking calls (camera grabs, inspection, state-file writes) off the asyncio loop.

Calls run in order on one daemon thread, so a device handle is never used from
two threads, and a call that hangs (a camera driver, a runaway inspection) can
neither block the loop nor keep the process alive at exit.  ``run(..., timeout_s=)``
bounds the wait; the call itself cannot be interrupted, so the worker remembers
when the running call started and how long it was given: ``overdue_s`` tells the
daemon's health check that the thread is stuck past its budget, and a call
whose caller already gave up is skipped instead of run late.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from typing import Any, Callable


class Worker:
    """``await worker.run(fn, *args)`` runs ``fn(*args)`` on the worker's thread and returns its result."""

    def __init__(self, name: str):
        self.name = name
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._running: tuple[float, float | None] | None = None  # (monotonic start, timeout_s) of the call in progress
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self._one(*job)
            del job  # nothing of a finished call stays referenced here (an old inspector held until the next call)

    def _one(self, loop, future, fn, args, timeout_s) -> None:
        if future is not None and future.cancelled():  # the caller timed out while this waited in the queue
            return
        self._running = (time.monotonic(), timeout_s)
        try:
            outcome = (True, fn(*args))
        except BaseException as e:  # handed to the awaiting coroutine, which decides
            outcome = (False, e)
        finally:
            self._running = None
        if future is None:  # submitted: nobody waits for the outcome
            return
        try:
            loop.call_soon_threadsafe(_settle, future, outcome)
        except RuntimeError:  # the loop has closed: nobody is waiting any more
            pass

    async def run(self, fn: Callable, *args, timeout_s: float | None = None) -> Any:
        """``fn(*args)``'s result; ``asyncio.TimeoutError`` when it has not returned within ``timeout_s``."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        self._jobs.put((loop, future, fn, args, timeout_s))
        return await (future if timeout_s is None else asyncio.wait_for(future, timeout_s))

    def submit(self, fn: Callable, *args) -> None:
        """Run ``fn(*args)`` after the queued calls, dropping its result and errors (work ahead of need)."""
        self._jobs.put((None, None, fn, args, None))

    @property
    def busy(self) -> bool:
        return self._running is not None

    def overdue_s(self) -> float | None:
        """How long the running call has overrun its ``timeout_s`` (None: idle, within it, or unbounded)."""
        running = self._running
        if running is None or running[1] is None:
            return None
        over = time.monotonic() - running[0] - running[1]
        return over if over > 0 else None

    def close(self, timeout_s: float = 0.0) -> bool:
        """Stop after the queued calls; wait up to ``timeout_s``; True when the thread has ended."""
        self._jobs.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()


def _settle(future: asyncio.Future, outcome: tuple) -> None:
    if future.cancelled():
        return
    ok, value = outcome
    future.set_result(value) if ok else future.set_exception(value)
