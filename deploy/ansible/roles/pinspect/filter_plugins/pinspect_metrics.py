"""Filters that read a pinspect daemon's /metrics (Prometheus text format) for the roll-out's checks.

``pinspect_metrics``: the scrape as {cycles, results: {code: n}, ready, camera_ok, bundles: {part: version}}
(service/web/metrics.py names them); ``pinspect_window``: two scrapes as the cycles between them, how
many were not accepted, and that share.  Run on the controller: the scrape comes from the box's own
``uri`` task.
"""

from __future__ import annotations

import re

from ansible.errors import AnsibleFilterError

_SAMPLE = re.compile(r'^(?P<name>[a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(?P<labels>[^}]*)\})?\s+(?P<value>\S+)')
_LABEL = re.compile(r'(\w+)="([^"]*)"')


def pinspect_metrics(text: str) -> dict:
    out: dict = {"cycles": None, "results": {}, "ready": None, "camera_ok": None, "bundles": {}}
    for line in text.splitlines():
        m = _SAMPLE.match(line)
        if not m or line.startswith("#"):
            continue
        name, value, labels = m["name"], float(m["value"]), dict(_LABEL.findall(m["labels"] or ""))
        if name == "pinspect_cycles_total":
            out["cycles"] = value
        elif name == "pinspect_results_total":
            out["results"][labels["code"]] = value
        elif name == "pinspect_ready":
            out["ready"] = value
        elif name == "pinspect_camera_ok":
            out["camera_ok"] = value
        elif name == "pinspect_bundle_version":
            out["bundles"][labels["part"]] = int(value)
    if out["cycles"] is None:
        raise AnsibleFilterError("pinspect_metrics: no pinspect_cycles_total in the scrape (not a pinspect daemon's /metrics?)")
    return out


def pinspect_window(end: dict, start: dict) -> dict:
    cycles = end["cycles"] - start["cycles"]
    accepted = end["results"].get("accept", 0.0) - start["results"].get("accept", 0.0)
    rejects = cycles - accepted
    return {"cycles": int(cycles), "rejects": int(rejects), "reject_rate": rejects / cycles if cycles else 0.0}


class FilterModule:
    def filters(self):
        return {"pinspect_metrics": pinspect_metrics, "pinspect_window": pinspect_window}
