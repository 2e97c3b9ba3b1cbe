"""Calibration boards: the spec (compact string or YAML), their corner geometry, printable image and detection.

Board spec, either a compact string::

    charuco:squares=11x8,square_mm=8,marker_mm=6,dict=DICT_5X5_100[,legacy=true]
    chessboard:inner=9x6,square_mm=20

or a YAML file (``*.yaml`` / ``*.yml``) with the same keys and ``type``::

    board: {type: charuco, squares: 11x8, square_mm: 8, marker_mm: 6, dict: DICT_5X5_100}

``squares`` counts squares across x by down y; ``inner`` counts the inner
(chessboard) corners.  ``legacy`` selects OpenCV's pre-4.6 ChArUco layout for
even row counts (boards from calib.io and other third-party generators).
Board frame: origin at the board's top-left square corner, x along the
columns, y along the rows, z into the board (so the printed side faces -z), mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from service.core.config_schema import ConfigError, Section, Value, load, positive, validate
from service.core.errors import UserError
from service.core.imaging import grey8

KINDS = ("charuco", "chessboard")
_DICTS = tuple(sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")))
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
_EXAMPLE = "e.g. charuco:squares=11x8,square_mm=8,marker_mm=6,dict=DICT_5X5_100 or chessboard:inner=9x6,square_mm=20"


def _grid_check(v):
    try:
        a, b = (int(x) for x in v.lower().split("x"))
    except ValueError:
        return f"expected COLSxROWS like 11x8, got '{v}'"
    return None if a >= 2 and b >= 2 else f"need at least 2x2, got '{v}'"


_BOARD_FIELDS = {
    "type": Value("str", doc="charuco or chessboard", choices=KINDS),
    "squares": Value("str", None, "ChArUco: squares across x by down y, e.g. 11x8", check=_grid_check),
    "inner": Value("str", None, "chessboard: inner corners across x by down y, e.g. 9x6", check=_grid_check),
    "square_mm": Value("number", doc="square side, mm", check=positive),
    "marker_mm": Value("number", None, "ChArUco: marker side, mm", check=positive),
    "dict": Value("str", "DICT_5X5_100", "ChArUco: ArUco dictionary", choices=_DICTS),
    "legacy": Value("bool", False, "ChArUco: OpenCV's pre-4.6 layout for even row counts"),
}
BOARD_SCHEMA = Section(_BOARD_FIELDS)
_FILE_SCHEMA = Section({"board": BOARD_SCHEMA})


@dataclass(frozen=True)
class BoardSpec:
    """A planar target; ``cols`` x ``rows`` are squares (ChArUco) or inner corners (chessboard)."""

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(columns, rows) of the corners the detector reports."""
        return (self.cols - 1, self.rows - 1) if self.kind == "charuco" else (self.cols, self.rows)

    @property
    def corner_count(self) -> int:
        c, r = self.corner_grid
        return c * r

    @property
    def extent_mm(self) -> tuple[float, float]:
        """Printed pattern size (width, height), mm: for a chessboard one square beyond the inner corners."""
        c, r = self.corner_grid
        return (c + 1) * self.square_mm, (r + 1) * self.square_mm

    def object_points(self) -> np.ndarray:
        """(N, 3) corners in the board frame, mm, in detector id order (row-major)."""
        c, r = self.corner_grid
        i, j = np.meshgrid(np.arange(c), np.arange(r))
        pts = np.stack([(i.ravel() + 1) * self.square_mm, (j.ravel() + 1) * self.square_mm, np.zeros(c * r)], 1)
        return pts.astype(np.float64)

    def describe(self) -> str:
        if self.kind == "charuco":
            s = f"charuco:squares={self.cols}x{self.rows},square_mm={self.square_mm:g},marker_mm={self.marker_mm:g},dict={self.dictionary}"
            return s + (",legacy=true" if self.legacy else "")
        return f"chessboard:inner={self.cols}x{self.rows},square_mm={self.square_mm:g}"

    def charuco_board(self) -> "cv2.aruco.CharucoBoard":
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)
        b.setLegacyPattern(self.legacy)
        return b

    def pattern_image(self, px_per_square: int) -> np.ndarray:
        """The printed pattern as uint8 (white 255, black 0), exactly ``px_per_square`` pixels per square."""
        w, h = (round(e / self.square_mm) * px_per_square for e in self.extent_mm)
        if self.kind == "charuco":
            return self.charuco_board().generateImage((w, h), marginSize=0, borderBits=1)
        j, i = np.mgrid[0:h, 0:w] // px_per_square
        return np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)


def parse_board_spec(spec: str) -> BoardSpec:
    """A compact spec string or a YAML file path -> BoardSpec; raises UserError (one line)."""
    if spec.lower().endswith((".yaml", ".yml")):
        if not Path(spec).exists():
            raise UserError(f"{spec}: board file not found")
        return _board_from_dict(load(spec, _FILE_SCHEMA)["board"], source=spec)
    where = f"board spec '{spec}'"
    kind, sep, rest = spec.partition(":")
    if not sep or kind.strip().lower() not in KINDS:
        raise UserError(f"{where}: expected KIND:key=value,... with KIND charuco or chessboard ({_EXAMPLE})")
    d = {"type": kind.strip().lower()}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise UserError(f"{where}: '{item}' is not key=value ({_EXAMPLE})")
        text = value.strip()
        d[key.strip()] = text if key.strip() in ("squares", "inner", "dict") else yaml.safe_load(text)
    return _board_from_dict(validate(BOARD_SCHEMA, d, source=where), source=where)


def _board_from_dict(d: dict, *, source: str) -> BoardSpec:
    kind = d["type"]
    need, refuse = (("squares", "marker_mm"), ("inner",)) if kind == "charuco" else (("inner",), ("squares", "marker_mm"))
    for k in need:
        if d[k] is None:
            raise ConfigError(f"{source}: {k}: missing, a {kind} board needs it ({_EXAMPLE})")
    for k in refuse:
        if d[k] is not None:
            raise ConfigError(f"{source}: {k}: not a {kind} key ({_EXAMPLE})")
    cols, rows = (int(x) for x in d["squares" if kind == "charuco" else "inner"].lower().split("x"))
    if kind == "chessboard":
        return BoardSpec("chessboard", cols, rows, d["square_mm"])
    if d["marker_mm"] >= d["square_mm"]:
        raise ConfigError(f"{source}: marker_mm: must be smaller than square_mm ({d['marker_mm']:g} >= {d['square_mm']:g})")
    spec = BoardSpec("charuco", cols, rows, d["square_mm"], d["marker_mm"], d["dict"], d["legacy"])
    markers = cols * rows // 2
    size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary)).bytesList.shape[0]
    if markers > size:
        raise ConfigError(f"{source}: dict: {spec.dictionary} has {size} markers, the board needs {markers} (pick a larger dictionary)")
    return spec


@dataclass(frozen=True)
class Detection:
    """Board corners found in one image: ``ids`` (N,) into ``BoardSpec.object_points``, ``pixels`` (N, 2)."""

    ids: np.ndarray
    pixels: np.ndarray


class BoardDetector:
    """Finds a board's corners with sub-pixel accuracy; built once per board (the ChArUco detector is reused)."""

    def __init__(self, board: BoardSpec, *, min_corners: int = 12):
        self.board = board
        self.min_corners = min_corners
        self._charuco = None
        if board.kind == "charuco":
            params = cv2.aruco.CharucoParameters()
            params.minMarkers = 2
            self._charuco = cv2.aruco.CharucoDetector(board.charuco_board(), params)

    def detect(self, gray: np.ndarray) -> Detection | None:
        """(H, W) uint8 image -> the corners, or None when fewer than ``min_corners`` were found."""
        if self._charuco is not None:
            corners, ids, _, _ = self._charuco.detectBoard(gray)
            if ids is None or len(ids) < self.min_corners:
                return None
            return Detection(ids.ravel().astype(np.int64), self._refine(gray, corners.reshape(-1, 2)))
        found, corners = cv2.findChessboardCornersSB(gray, self.board.corner_grid, flags=cv2.CALIB_CB_ACCURACY)
        if not found:
            return None
        return Detection(np.arange(self.board.corner_count), self._black_first(gray, corners.reshape(-1, 2).astype(np.float64)))

    def _black_first(self, gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """Order chessboard corners so the board's first square (black) is at corner 0.

        The detector may start at either end of the board; for a board with
        an odd number of inner corners in total the two ends differ in colour.
        """
        c0, c1, down = corners[0], corners[1], corners[self.board.corner_grid[0]]
        first = c0 - (c1 - c0) / 2 - (down - c0) / 2  # centre of the corner square beyond corner 0
        second = first + (c1 - c0)
        h, w = gray.shape
        a, b = (gray[int(np.clip(round(p[1]), 0, h - 1)), int(np.clip(round(p[0]), 0, w - 1))] for p in (first, second))
        return corners[::-1].copy() if int(a) > int(b) else corners

    def _refine(self, gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """Sub-pixel refinement with the largest window that stays clear of the markers' edges.

        The window's half-width is 80 % of the white gap between a corner and
        the nearest marker, measured on the image by the corner spacing.
        """
        d = np.linalg.norm(corners[:, None] - corners[None], axis=2)
        np.fill_diagonal(d, np.inf)
        spacing_px = float(np.median(d.min(axis=1)))
        gap = (1.0 - self.board.marker_mm / self.board.square_mm) / 2 * spacing_px
        half = max(2, int(0.8 * gap))
        pts = corners.astype(np.float32).reshape(-1, 1, 2).copy()
        cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), _SUBPIX_CRITERIA)
        return pts.reshape(-1, 2).astype(np.float64)


def read_gray(path: str | Path) -> np.ndarray:
    """An image file as (H, W) uint8 grey (16-bit images are scaled down); raises UserError when unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        hint = "file not found" if not Path(path).exists() else "not an image OpenCV can read, or damaged"
        raise UserError(f"{path}: cannot read image ({hint}): save captures as PNG, TIFF or JPEG")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype not in (np.uint8, np.uint16):
        raise UserError(f"{path}: unsupported pixel type {img.dtype}: save captures as 8- or 16-bit images")
    return grey8(img)


def detect_images(
    paths: list[str | Path], board: BoardSpec, *, show_progress: bool = False
) -> tuple[list[Detection | None], tuple[int, int]]:
    """Detections per image (None where the board was not found) and the common image size (width, height)."""
    from setup_tools.progress import progress

    detector = BoardDetector(board)
    out, size = [], None
    for p in progress(paths, desc="detecting board", enabled=show_progress):
        gray = read_gray(p)
        s = (gray.shape[1], gray.shape[0])
        if size is not None and s != size:
            raise UserError(f"{p}: image is {s[0]}x{s[1]}, the others {size[0]}x{size[1]}: use images of one camera and resolution")
        size = s
        out.append(detector.detect(gray))
    return out, size
