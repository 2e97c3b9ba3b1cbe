"""Image-file cameras: a simulated set replayed in order, and any image file or folder.

``ReplayCamera`` serves a ``pinspect-setup simulate`` set's ``frame_NNNN.png`` in
frame-number order and ignores the ``.json`` truth files (the device never sees
the truth).  ``FolderCamera`` serves one image file, or every image in a folder
sorted by name.  Both loop when asked; past the end without looping a grab is a
lost camera (CAMERA_FAULT), as a disconnected camera would be.  The next file
is decoded ahead (``prefetch``) while the current frame is inspected, as a
real camera delivers frames already decoded; files have no exposure time, so
the next file in order is "the frame taken after the trigger".  Every file's size is
read from its header (PNG, TIFF, BMP, JPEG, PNM: what the folder camera lists) before
it is decoded, and a file of another size than ``frame_size`` (or more than the
contract's image cap a side), or of any other format, is refused: a 20000x20000 file
is a bad frame, not a 1.4 GB decode.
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


_HEAD_BYTES = 64 * 2**10  # a JPEG's size sits after its APP segments (EXIF, ICC): within this much in practice


def image_size(path: str | Path) -> tuple[int, int] | None:
    """(width, height) from an image file's header (PNG, TIFF, BMP, JPEG, PNM), without decoding it; None
    when the first bytes are none of these or name no size (OpenCV might still decode such a file)."""
    with open(path, "rb") as f:
        head = f.read(_HEAD_BYTES)
    try:
        for sniff in (_png_size, _bmp_size, _tiff_size, _jpeg_size, _pnm_size):
            size = sniff(head)
            if size is not None:
                return size
    except (struct.error, ValueError, IndexError):  # a header cut short
        return None
    return None


def _png_size(head: bytes):
    if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR":
        return struct.unpack(">II", head[16:24])
    return None


def _bmp_size(head: bytes):
    if head[:2] != b"BM":
        return None
    if struct.unpack("<I", head[14:18])[0] == 12:  # OS/2 BITMAPCOREHEADER: 16-bit sides
        return struct.unpack("<HH", head[18:22])
    w, h = struct.unpack("<ii", head[18:26])
    return abs(w), abs(h)  # a negative height: rows stored top-down


def _tiff_size(head: bytes):
    order = {b"II*\0": "<", b"MM\0*": ">"}.get(head[:4])
    if order is None:
        return None
    ifd = struct.unpack(order + "I", head[4:8])[0]  # the first page: what OpenCV decodes
    sides = {}
    for k in range(struct.unpack(order + "H", head[ifd : ifd + 2])[0]):
        tag, kind = struct.unpack(order + "HH", head[ifd + 2 + 12 * k : ifd + 6 + 12 * k])
        if tag in (256, 257):  # ImageWidth, ImageLength: SHORT or LONG
            at = ifd + 10 + 12 * k
            sides[tag] = struct.unpack(order + ("H" if kind == 3 else "I"), head[at : at + (2 if kind == 3 else 4)])[0]
    return (sides[256], sides[257]) if len(sides) == 2 else None


def _jpeg_size(head: bytes):
    if head[:2] != b"\xff\xd8":
        return None
    at = 2
    while at + 9 <= len(head):
        if head[at] != 0xFF:
            return None
        marker = head[at + 1]
        if marker == 0xFF:  # fill byte
            at += 1
            continue
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start of frame: the image's size
            h, w = struct.unpack(">HH", head[at + 5 : at + 9])
            return w, h
        at += 2 + struct.unpack(">H", head[at + 2 : at + 4])[0]
    return None


def _pnm_size(head: bytes):
    if len(head) < 2 or head[:1] != b"P" or head[1:2] not in b"123456":
        return None
    text = re.sub(rb"#[^\n]*", b" ", head[2:256])  # comments may sit between the fields
    fields = text.split()
    return (int(fields[0]), int(fields[1])) if len(fields) >= 2 else None


def read_frame(path: str | Path, frame_size: tuple[int, int] | None = None) -> np.ndarray:
    """An image file as the camera's grey (H, W) uint8/uint16 frame: colour converted to grey (as a camera's
    frame is); ``CameraError(lost=False)`` when the file cannot be decoded, or when its header names another
    size than ``frame_size`` (without one: more than the contract's image cap a side) or none at all, which
    is refused before a byte is decoded."""
    size = image_size(path)
    if size is None:
        raise CameraError(f"{path}: cannot be decoded as an image (no PNG, TIFF, BMP, JPEG or PNM header "
                          "naming its size); not decoded", lost=False)
    if size != frame_size if frame_size else max(size) > MAX_IMAGE_SIDE:
        expected = f"the recipe's camera is {frame_size[0]}x{frame_size[1]}" if frame_size else f"at most {MAX_IMAGE_SIDE} px a side"
        raise CameraError(f"{path} is {size[0]}x{size[1]} px, {expected}; not decoded", lost=False)
    return as_gray(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), str(path))


def read_frame_file(path: str | Path, what: str = "") -> np.ndarray:
    """``read_frame`` for a file a person named: a file that cannot be decoded, or is larger than the image
    cap, is a one-line ``UserError`` (``what`` names the option, e.g. "--frame")."""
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
        try:
            return read_frame(f, self.frame_size)
        except CameraError as e:
            raise CameraError(f"{self.name}: {e}", lost=False) from None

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
