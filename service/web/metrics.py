"""Fleet metrics in Prometheus' text format (``prometheus_client``), scraped at /metrics.

One registry per daemon (not the library's global one), so several daemons in one process (the
tests) each report their own.  Counters move when a result is published; the camera state,
heartbeat, READY, the error code and the kernels' form (``service.vision.kernels.status``) are read at
scrape time.
"""

from __future__ import annotations

from typing import Callable

from prometheus_client import CollectorRegistry, Counter, Enum, Gauge, Histogram, Info, generate_latest

from service import __version__
from service.vision import kernels
from service.vision.result import ResultCode

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"  # the text format every Prometheus reads (names here need no escaping)
# trigger -> RESULT_VALID, seconds: the cells' cycles run 50-200 ms, a timeout 2 s
CYCLE_BUCKETS = (0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.75, 1.0, 2.0, 5.0)


class Metrics:
    """The daemon's metrics; ``observe`` per published result, ``exposition()`` per scrape."""

    def __init__(self, *, camera_ok: Callable[[], bool], heartbeat: Callable[[], int], ready: Callable[[], bool],
                 error_code: Callable[[], int]):
        r = self.registry = CollectorRegistry(auto_describe=True)
        Info("pinspect", "pinspect software", registry=r).info({"version": __version__})
        self.cycles = Counter("pinspect_cycles", "trigger cycles answered (every trigger gets a result)", registry=r)
        self.results = Counter("pinspect_results", "published results by RESULT_CODE", ["code"], registry=r)
        for code in ResultCode:  # every code from the first scrape on: a rate over a series that appears later is lost
            self.results.labels(code.name.lower())
        self.cycle_seconds = Histogram("pinspect_cycle_seconds", "trigger to RESULT_VALID", buckets=CYCLE_BUCKETS, registry=r)
        Gauge("pinspect_camera_ok", "1 while the camera is open (CAMERA_OK)", registry=r).set_function(lambda: float(camera_ok()))
        Gauge("pinspect_heartbeat", "the HEARTBEAT register (+1 per heartbeat period, wraps at 65536)",
              registry=r).set_function(lambda: float(heartbeat()))
        Gauge("pinspect_ready", "1 while STATUS READY is set", registry=r).set_function(lambda: float(ready()))
        Gauge("pinspect_error_code", "the latched ERROR_CODE; 0 = none", registry=r).set_function(lambda: float(error_code()))
        Gauge("pinspect_kernels_compiled", "1 while the compiled (numba) kernels serve, 0 while the numpy form does",
              registry=r).set_function(lambda: float(kernels.status()["form"] == "compiled"))
        self.kernels_state = Enum("pinspect_kernels_state", "the compiled kernels' warm-up", registry=r,
                                  states=["unavailable", "compiling", "ready", "failed"])
        self.bundle = Gauge("pinspect_bundle_version", "version of the active recipe's bundle", ["recipe", "part"], registry=r)

    def observe(self, code: ResultCode, cycle_ms: float) -> None:
        self.cycles.inc()
        self.results.labels(code.name.lower()).inc()
        self.cycle_seconds.observe(cycle_ms / 1000)

    def recipe_loaded(self, recipe: int, part: str, version: int) -> None:
        self.bundle.clear()
        self.bundle.labels(str(recipe), part).set(version)

    def exposition(self) -> bytes:
        self.kernels_state.state(kernels.status()["state"])
        return generate_latest(self.registry)
