"""The camera model shared by the simulator, the set-up and the device: OpenCV pinhole + distortion.

Pixels are (u, v) = (column, row) with the centre of the top-left pixel at (0, 0),
as in OpenCV.  Camera frame: x right, y down, z forward, millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

# The paper's cell: f = 1733 px, part about 150 mm away (~0.087 mm per pixel).
DEFAULT_FOCAL_PX = 1733.0
DEFAULT_SIZE = (1920, 1080)


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics ``K`` (3x3), distortion ``dist`` (OpenCV order k1 k2 p1 p2 [k3 ...]) and image size."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    _has_distortion: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        if dist.size not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"dist must have 0, 4, 5, 8, 12 or 14 coefficients, got {dist.size}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "_has_distortion", bool(np.any(dist != 0)))

    @classmethod
    def default(cls) -> "CameraModel":
        w, h = DEFAULT_SIZE
        K = np.array([[DEFAULT_FOCAL_PX, 0, (w - 1) / 2], [0, DEFAULT_FOCAL_PX, (h - 1) / 2], [0, 0, 1]])
        return cls(K=K, dist=np.zeros(5), width=w, height=h)

    @property
    def has_distortion(self) -> bool:
        return self._has_distortion

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) points in the camera frame (mm) -> (N, 2) pixels (u, v), distortion applied."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if not self._has_distortion:
            uvw = p @ self.K.T
            return uvw[:, :2] / uvw[:, 2:3]
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels -> (N, 2) pixels of the ideal pinhole camera with the same K."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self._has_distortion:
            return uv.copy()
        out = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, P=self.K)
        return out.reshape(-1, 2)

    def to_dict(self) -> dict:
        return {
            "width": int(self.width),
            "height": int(self.height),
            "fx": float(self.K[0, 0]),
            "fy": float(self.K[1, 1]),
            "cx": float(self.K[0, 2]),
            "cy": float(self.K[1, 2]),
            "dist": [float(d) for d in self.dist],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        K = np.array([[d["fx"], 0.0, d["cx"]], [0.0, d["fy"], d["cy"]], [0.0, 0.0, 1.0]])
        return cls(K=K, dist=np.asarray(d.get("dist", []), dtype=np.float64), width=int(d["width"]), height=int(d["height"]))
