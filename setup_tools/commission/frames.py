"""The IMAGES folder of ``commission``: frames of good parts as the robot presents them, unlabelled.

One view: every ``*.png`` (and other image files) is a frame.  A bundle of several views: ``NAME.png``
is the first view, ``NAME.viewK.png`` view K of the same part (``setup_tools.sim.simulate.view_image_name``).
A folder the bundle cannot learn from (none, frames of another size, a view missing) is refused with one
line; frames that merely show no part are the learning's business (listed, not fatal).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.core.errors import UserError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")
_VIEW = re.compile(r"^(?P<stem>.+)\.view(?P<k>[1-9])$")


@dataclass(frozen=True)
class Frame:
    """One presented part: its name and one grey image per view (uint8 or uint16, (H, W))."""

    name: str
    images: tuple
    sha256: tuple  # of each view's file


def read_frames(folder: str | Path, *, views: int, size: tuple[int, int]) -> list[Frame]:
    """The frames of ``folder`` in name order, each with ``views`` images of ``size`` (width, height) px."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: not a folder of frames")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise UserError(f"{folder}: no frames (expected {', '.join(IMAGE_SUFFIXES)} files of good parts)")
    groups: dict[str, dict[int, Path]] = {}
    for p in files:
        m = _VIEW.match(p.stem)
        stem, k = (m.group("stem"), int(m.group("k"))) if m else (p.stem, 0)
        if k >= views:
            raise UserError(f"{p}: view {k + 1} of a frame, the bundle has {views} view(s)")
        groups.setdefault(stem, {})[k] = p
    frames = []
    for stem in sorted(groups):
        g = groups[stem]
        missing = [k for k in range(views) if k not in g]
        if missing:
            want = g[next(iter(g))].with_name(stem + (".png" if missing[0] == 0 else f".view{missing[0]}.png"))
            raise UserError(f"{folder}: frame '{stem}' lacks view {missing[0] + 1} ({want.name})")
        images, sums = [], []
        for k in range(views):
            data = g[k].read_bytes()
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise UserError(f"{g[k]}: not a readable image")
            if image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
            if (image.shape[1], image.shape[0]) != tuple(size):
                raise UserError(f"{g[k]}: {image.shape[1]}x{image.shape[0]} px, the bundle's camera takes {size[0]}x{size[1]}")
            images.append(image)
            sums.append(hashlib.sha256(data).hexdigest())
        frames.append(Frame(stem, tuple(images), tuple(sums)))
    return frames
