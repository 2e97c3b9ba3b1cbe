"""The matcher's inner loops in two forms, and which one serves.

``numpy_form``: the reference, and the path without numba; ``compiled``: the same arithmetic compiled
with numba (the ``device`` extra); ``types``: what both take and return.  ``current`` picks the form
per call: the compiled one once a background thread has compiled or loaded it (``start_warm_up``),
the numpy one before and where numba is missing or failed; ``status`` says which, for the log, the
page, ``/metrics`` and ``pinspect status``.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from service.vision.kernels import numpy_form

log = logging.getLogger("pinspect.vision")

_lock = threading.Lock()
_compiled = None  # service.vision.kernels.compiled once compiled or loaded from its cache
_warming: threading.Thread | None = None
_state, _error = "unavailable", "not started"  # see ``status``


def start_warm_up() -> None:
    """Compile (or load from numba's cache) the compiled kernels in a background thread, once per process.

    Importing numba and loading its kernels takes seconds on a small box (compiling them, the first
    start after an install, a minute); a daemon should not wait for it to be READY, and a trigger
    meanwhile is served by the numpy form (``current``): the same results to rounding, at numpy speed.
    The daemon starts it when a recipe loads, ``evaluate_set`` before its frames; a one-shot
    ``pinspect inspect`` does not (one frame runs the numpy form)."""
    global _warming, _state, _error
    with _lock:
        if _warming is not None:
            return
        _state, _error = "compiling", None
        _warming = threading.Thread(target=_warm_up, name="kernels-warm-up", daemon=True)
        _warming.start()


def _warm_up() -> None:
    global _compiled, _state, _error
    try:
        from service.vision.kernels import compiled
    except ImportError as e:  # where numba is not installed
        _state, _error = "unavailable", f"{type(e).__name__}: {e}"
        return
    try:
        compiled.warm_up()
    except Exception as e:  # pragma: no cover - a broken numba install: the numpy form serves
        log.warning("compiled kernels unavailable, the numpy form serves: %s: %s", type(e).__name__, e)
        _state, _error = "failed", f"{type(e).__name__}: {e}"
        return
    _compiled = compiled
    _state = "ready"
    log.info("compiled kernels ready")


def wait_for_compiled(timeout_s: float | None = None) -> bool:
    """Wait for the background warm-up (``start_warm_up``); True when the compiled kernels are in use."""
    start_warm_up()
    _warming.join(timeout_s)
    return _compiled is not None


def current(dist: np.ndarray):
    """The compiled form once warm and where it models the camera's distortion, else the numpy form."""
    c = _compiled
    return c if c is not None and c.supports(dist) else numpy_form


def status() -> dict:
    """Which kernels serve: ``{"form": "compiled" | "numpy", "state": ..., "error": str | None}``.

    state: "compiling" (the warm-up runs; the numpy form serves meanwhile), "ready" (compiled or loaded),
    "failed" (numba is there but the warm-up raised: ``error``), "unavailable" (numba is not installed,
    or no warm-up was started in this process: ``error`` says which).  A camera with tilted-sensor
    distortion terms is served by the numpy form even when the state is "ready" (``compiled.supports``).
    """
    return {"form": "compiled" if _compiled is not None else "numpy", "state": _state, "error": _error}
