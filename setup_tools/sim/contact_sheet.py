"""A contact sheet of a simulated set: thumbnails with the truth drawn on, for a person to check."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from service.core.imaging import grey8

GREEN = (60, 200, 60)
RED = (40, 40, 230)


def write_contact_sheet(set_dir: str | Path, out_png: str | Path, *, columns: int = 4, max_frames: int = 12,
                        thumb_width: int = 480) -> Path:
    """Tile up to ``max_frames`` frames; pin tips marked green (straight) or red (bent, with deviation)."""
    set_dir = Path(set_dir)
    truths = sorted(set_dir.glob("frame_*.json"))[:max_frames]
    if not truths:
        raise FileNotFoundError(f"{set_dir}: no frames")
    tiles = []
    for tf in truths:
        truth = json.loads(tf.read_text())
        img = cv2.imread(str(set_dir / truth["image"]), cv2.IMREAD_UNCHANGED)
        img = grey8(img)
        scale = thumb_width / img.shape[1]
        thumb = cv2.cvtColor(cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
        for pin in truth["pins"]:
            u, v = (np.asarray(pin["tip_px"]) * scale).round().astype(int)
            colour = RED if pin["bent"] else GREEN
            cv2.circle(thumb, (int(u), int(v)), 5, colour, 1, cv2.LINE_AA)
            if pin["bent"]:
                cv2.putText(thumb, f"{pin['tip_deviation_mm']:.2f}", (int(u) + 6, int(v)), cv2.FONT_HERSHEY_SIMPLEX,
                            0.35, colour, 1, cv2.LINE_AA)
        s = truth["in_hand"]
        label = f"#{truth['index']} dx {s['dx_mm']:+.2f} dy {s['dy_mm']:+.2f} dth {s['dtheta_deg']:+.1f}"
        cv2.putText(thumb, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(thumb)
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * h, min(columns, len(tiles)) * w, 3), dtype=np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = t
    out_png = Path(out_png)
    if not cv2.imwrite(str(out_png), sheet):
        raise OSError(f"cannot write {out_png}")
    return out_png
