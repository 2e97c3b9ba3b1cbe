"""Bundle file + IMAGES folder -> the next bundle version, commissioned, written and signed like a build."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

from service.bundle.archive import read_bundle, write_bundle
from service.bundle.contract import view_count
from service.core.errors import UserError
from setup_tools.commission.frames import read_frames
from setup_tools.commission.learn import commission
from setup_tools.commission.views import commission_views


def commission_bundle(bundle_path: str | Path, images: str | Path, out: str | Path, *,
                      signing_key: bytes | None = None) -> dict:
    """Commission ``bundle_path`` on the frames in ``images`` and write ``out``; the report (JSON-able)."""
    t0 = time.perf_counter()
    bundle_path, out = Path(bundle_path), Path(out)
    if out.resolve() == bundle_path.resolve():
        raise UserError(f"{out}: the commissioned bundle must not replace the one it was learned from")
    bundle = read_bundle(bundle_path)
    cam = bundle.manifest["camera"]
    frames = read_frames(images, views=view_count(bundle.manifest), size=(cam["width"], cam["height"]))
    learn = commission_views if bundle.manifest.get("views") else commission  # several views: the views' fixed bias too
    done = learn(bundle, frames, bundle_sha256=hashlib.sha256(bundle_path.read_bytes()).hexdigest())
    write_bundle(out, done.manifest, done.arrays, preview_png=done.preview_png, signing_key=signing_key)
    m = done.manifest
    return {
        "bundle": str(out),
        "part_id": m["part"]["id"],
        "version": m["part"]["version"],
        "from_version": m["commissioning"]["from_version"],
        "signed": signing_key is not None,
        "frames": len(frames),
        "frames_used": m["commissioning"]["frames_used"],
        "excluded": done.excluded,
        "changes": done.changes,
        "before": done.figures["before"],
        "after": done.figures["after"],
        "seconds": round(time.perf_counter() - t0, 2),
    }
