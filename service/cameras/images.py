"""Image-file cameras: a simulated set replayed in order, and any image file or folder.

``ReplayCamera`` serves a ``pinspect-setup simulate`` set's ``frame_NNNN.png`` in
frame-number order and ignores the ``.json`` truth files (the device never sees
the truth).  ``FolderCamera`` serves one image file, or every image in a folder
sorted by name.  Both loop when asked; past the end without looping a grab is a
lost camera (CAMERA_FAULT), as a disconnected camera would be.  The next file
is decoded ahead (``prefetch``) while the current frame is inspected, as a
real camera delivers frames already decoded; files have no exposure time, so
the next file in order is "the frame taken after the trigger".  A PNG whose header
names another size than ``frame_size`` (or more than the contract's image cap) is
refused before it is decoded: a 20000x20000 file is a bad frame, not 400 MB.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import cv2
import numpy as np

from service.bundle.contract import MAX_IMAGE_SIDE
from service.cameras.base import Camera, CameraError, as_gray
from service.core.errors import UserError

_FRAME = re.compile(r"^frame_(\d+)(?:\.view(\d+))?\.png$")
_IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_VIEW_STEM = re.compile(r"^(.*?)(?:\.view(\d+))?$")  # NAME or NAME.viewK


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk (the first 24 bytes), None for any other file."""
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


def read_frame(path: str | Path) -> np.ndarray:
    """An image file as the camera's grey (H, W) uint8/uint16 frame: colour converted to grey (as a camera's
    frame is); ``CameraError(lost=False)`` only when the file cannot be decoded at all."""
    return as_gray(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), str(path))


def read_frame_file(path: str | Path, what: str = "") -> np.ndarray:
    """``read_frame`` for a file a person named: a file that cannot be decoded is a one-line ``UserError``
    (``what`` names the option, e.g. "--frame")."""
    try:
        return read_frame(path)
    except CameraError as e:
        raise UserError(f"{what} {e}" if what else str(e)) from None


class _FileListCamera(Camera):
    def __init__(self, path: str | Path, *, loop: bool = True):
        self.path = Path(path)
        self.loop = loop
        self._files: list[Path] = []
        self._next = 0
        self._ahead: tuple[int, np.ndarray] | None = None  # (file index, decoded frame) from prefetch

    def _list(self) -> list[Path]:
        raise NotImplementedError

    def open(self) -> None:
        files = self._list()
        if not files:
            raise CameraError(f"{self.name}: no frames in {self.path}")
        self._files, self._next, self._ahead = files, 0, None

    def _index(self) -> int:
        """The file the next grab serves (wrapping when looping); CameraError past the end."""
        if not self._files:
            raise CameraError(f"{self.name}: not open")
        if self._next < len(self._files):
            return self._next
        if not self.loop:
            raise CameraError(f"{self.name}: all {len(self._files)} frames of {self.path} served (loop: false)")
        return 0

    def _read(self, i: int) -> np.ndarray:
        f = self._files[i]
        if not f.is_file():
            raise CameraError(f"{self.name}: {f} has gone")
        size, want = png_size(f), self.frame_size
        if size is not None and (size != want if want else max(size) > MAX_IMAGE_SIDE):
            expected = f"the recipe's camera is {want[0]}x{want[1]}" if want else f"at most {MAX_IMAGE_SIDE} px a side"
            raise CameraError(f"{self.name}: {f} is {size[0]}x{size[1]} px, {expected}; not decoded", lost=False)
        return read_frame(f)

    def grab(self, *, after_ns: int, timeout_s: float) -> np.ndarray:
        # files have no exposure time: the next file in order stands for the frame taken after the trigger
        i = self._index()
        ahead, self._ahead = self._ahead, None
        frame = ahead[1] if ahead is not None and ahead[0] == i else self._read(i)
        self._next = i + 1
        return frame

    def preview(self, *, timeout_s: float) -> np.ndarray:
        i = self._index()
        if self._ahead is None or self._ahead[0] != i:
            self._ahead = (i, self._read(i))  # the next grab takes it: a preview costs no second decode
        return self._ahead[1]

    def prefetch(self) -> None:
        """Decode the next file now (a PNG of 1920x1080 takes 10-30 ms), so the next grab is instant."""
        try:
            i = self._index()
            self._ahead = (i, self._read(i))
        except CameraError:
            self._ahead = None

    def close(self) -> None:
        self._files, self._ahead = [], None


class ReplayCamera(_FileListCamera):
    """A simulated set's frames (``frame_NNNN.png``) in frame-number order; a set of several views holds
    ``frame_NNNN.viewK.png`` too, served after view 0 of the same frame, as the robot presents them."""

    name = "replay"

    def _list(self) -> list[Path]:
        if not self.path.is_dir():
            raise CameraError(f"replay: {self.path} is not a folder")
        found = [((int(m.group(1)), int(m.group(2) or 0)), p) for p in self.path.iterdir() if (m := _FRAME.match(p.name))]
        return [p for _, p in sorted(found)]


class FolderCamera(_FileListCamera):
    """One image file, or every image file of a folder sorted by name."""

    name = "folder"

    def _list(self) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        if not self.path.is_dir():
            raise CameraError(f"folder: {self.path} does not exist")
        return sorted(p for p in self.path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file())


def view_groups(files: list, views: int) -> list[list]:
    """Image files grouped per part, as ``pinspect-setup simulate`` names a part's views: ``NAME.ext`` then
    ``NAME.view1.ext`` ...; a part missing a view is a user error."""
    named: dict = {}
    for f in files:
        m = _VIEW_STEM.match(f.stem)
        named.setdefault(m.group(1), {})[int(m.group(2) or 0)] = f
    groups = []
    for stem, by_view in sorted(named.items()):
        if sorted(by_view) != list(range(views)):
            raise UserError(f"{stem}: views {sorted(by_view)} found, the bundle has {views} (NAME.png, NAME.view1.png, ...)")
        groups.append([by_view[k] for k in range(views)])
    return groups
