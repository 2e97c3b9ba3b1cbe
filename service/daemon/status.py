"""What the daemon says about itself: the one-line status (systemd STATUS=, the log, the page's header),
the status document (status.json, read by ``pinspect status``) and the page's device document."""

from __future__ import annotations

import os

from service.vision import kernels


def kernels_line(k: dict) -> str:
    """``kernels.status()`` in words: "kernels compiled", "kernels numpy (compiling)", "kernels numpy (failed: ...)"."""
    if k["form"] == "compiled":
        return "kernels compiled"
    why = f": {k['error']}" if k["error"] and k["state"] == "failed" else ""
    return f"kernels numpy ({k['state']}{why})"


def status_line(d) -> str:
    """The daemon ``d`` (``service.daemon.app.Daemon``) in one line."""
    addr = d.endpoint.tcp_address if d.endpoint and d.endpoint.tcp_address else ("?", 0)
    r = d.recipe
    recipe = f"recipe {r.number} ({r.bundle.part_id} v{r.bundle.version})" if r else "no recipe"
    camera = "camera ok" if d.camera.ok else f"camera fault: {d.camera.fault}"
    behind = ", inspector behind (not READY)" if d.image.ready_held else ""
    return f"modbus {addr[0]}:{addr[1]}, {recipe}, {camera}{behind}, {kernels_line(kernels.status())}, {d.cycles} cycles"


def status_doc(d, *, running: bool = True) -> dict:
    """status.json: what ``pinspect status`` shows while the daemon runs and after it stopped."""
    r = d.recipe
    return {
        "running": running,
        "pid": os.getpid(),
        "config": d.cfg.get("source"),
        "modbus": list(d.endpoint.tcp_address) if d.endpoint and d.endpoint.tcp_address else None,
        "active_recipe": r.number if r else 0,
        "bundle": str(r.bundle.path) if r else None,
        "part": {"id": r.bundle.part_id, "version": r.bundle.version} if r else None,
        "teach_reference": r is not None and r.reference_g_T_obj is not None,
        "camera_ok": d.camera.ok,
        "camera_fault": None if d.camera.ok else d.camera.fault,
        "kernels": kernels.status(),
    }


def device_doc(d) -> dict:
    """For the page: the status document, the config's recipes and the store's versions (file reads: off the loop)."""
    try:
        store = d.store.listing()
    except OSError as e:
        store = [{"error": str(e)}]
    recipes = [{"number": r["number"], "bundle": r["bundle"] or None, "part": r["part"] or None,
                "min_score": r["min_score"]} for r in d.cfg["recipes"]]
    return {**status_doc(d), "status_line": status_line(d), "recipes": recipes, "store": store,
            "camera": {k: v for k, v in d.cfg["camera"].items() if k != "path"},
            "actions": d.cfg["web"]["actions"], "cycles": d.cycles, "capture": d.capture.doc()}
