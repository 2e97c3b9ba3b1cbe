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
import time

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


WARM_UP_ATTEMPTS = 8
_RETRY_S = (0.5, 30.0)  # the first retry's wait, doubling up to this: ~1 min over all attempts


def _warm_up() -> None:
    """Retried with a back-off: a busy start (a flood holding every fd while numba opens its cache) must not
    cost the process its compiled kernels for life; only a missing numba is final at once."""
    global _compiled, _state, _error
    for attempt in range(1, WARM_UP_ATTEMPTS + 1):
        try:
            from service.vision.kernels import compiled

            compiled.warm_up()
        except ModuleNotFoundError as e:
            if e.name in ("numba", "llvmlite"):  # not installed: the numpy form serves
                _state, _error = "unavailable", f"{type(e).__name__}: {e}"
                return
            _error = f"{type(e).__name__}: {e}"
        except Exception as e:  # e.g. OSError EMFILE under a flood: the numpy form serves meanwhile
            _error = f"{type(e).__name__}: {e}"
        else:
            _compiled, _state, _error = compiled, "ready", None
            log.info("compiled kernels ready%s", f" (attempt {attempt})" if attempt > 1 else "")
            return
        if attempt < WARM_UP_ATTEMPTS:
            wait_s = min(_RETRY_S[0] * 2 ** (attempt - 1), _RETRY_S[1])
            log.warning("compiled kernels' warm-up failed (attempt %d of %d), retrying in %.1f s: %s", attempt,
                        WARM_UP_ATTEMPTS, wait_s, _error)
            time.sleep(wait_s)
    log.warning("compiled kernels unavailable after %d attempts, the numpy form serves: %s", WARM_UP_ATTEMPTS, _error)
    _state = "failed"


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

    state: "compiling" (the warm-up runs or waits to retry, ``error`` the last attempt's; the numpy form
    serves meanwhile), "ready" (compiled or loaded), "failed" (numba is there but every one of
    ``WARM_UP_ATTEMPTS`` raised: ``error``), "unavailable" (numba is not installed,
    or no warm-up was started in this process: ``error`` says which).  A camera with tilted-sensor
    distortion terms is served by the numpy form even when the state is "ready" (``compiled.supports``).
    """
    return {"form": "compiled" if _compiled is not None else "numpy", "state": _state, "error": _error}
