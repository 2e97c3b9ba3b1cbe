"""Ground-truth board images: a planar board warped exactly through the camera model, then the sensor.

A plane maps to the pinhole image by a homography, so every output pixel is
traced back exactly: distorted pixel -> ideal pixel (``CameraModel.undistort_pixels``)
-> board point (inverse homography) -> the printed pattern (``cv2.remap``),
on a supersampled grid that is box-filtered down (the pixel's area).  Blur,
exposure and noise come from ``setup_tools.sim.sensor``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from setup_tools.calibration.board import BoardSpec
from setup_tools.sim.sensor import Disturbance, Sensor

_PX_PER_SQUARE = 256  # pattern texels per square: edges fall on texel boundaries
BLACK, WHITE, BACKGROUND = 0.05, 0.9, 0.3  # radiance of the print, the plate and what lies behind it


@lru_cache(maxsize=1)  # ~150 MB at 1920x1080, supersample 3
def _ideal_grid(fx, fy, cx, cy, dist, width, height, supersample):
    """Ideal (pinhole) u and v of the supersampled sample points of every output pixel: two (H*s, W*s) float32."""
    camera = CameraModel.from_dict({"fx": fx, "fy": fy, "cx": cx, "cy": cy, "dist": list(dist), "width": width, "height": height})
    s = supersample
    u = (np.arange(width * s) + 0.5) / s - 0.5
    v = (np.arange(height * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    ideal = camera.undistort_pixels(np.stack([uu.ravel(), vv.ravel()], 1)).astype(np.float32)
    return ideal[:, 0].reshape(height * s, width * s), ideal[:, 1].reshape(height * s, width * s)


def render_board(
    camera: CameraModel,
    board: BoardSpec,
    cam_T_board: np.ndarray,
    *,
    margin_squares: float = 1.0,
    supersample: int = 3,
    disturbance: Disturbance = Disturbance(),
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """(H, W) uint8 image of the board at ``cam_T_board`` (4x4, mm) on a white plate ``margin_squares`` wide."""
    c = camera.to_dict()
    u, v = _ideal_grid(c["fx"], c["fy"], c["cx"], c["cy"], tuple(c["dist"]), c["width"], c["height"], supersample)
    margin = round(margin_squares * _PX_PER_SQUARE)
    # ideal pixel -> board (x, y) mm (inverse homography) -> pattern texel (centre of texel 0 at 0.5 texel)
    texel_T_board = np.array([[_PX_PER_SQUARE / board.square_mm, 0, margin - 0.5],
                              [0, _PX_PER_SQUARE / board.square_mm, margin - 0.5],
                              [0, 0, 1]])
    Hinv = (texel_T_board @ np.linalg.inv(camera.K @ cam_T_board[:3][:, [0, 1, 3]])).astype(np.float32)
    w = u * Hinv[2, 0] + v * Hinv[2, 1] + Hinv[2, 2]
    mx = (u * Hinv[0, 0] + v * Hinv[0, 1] + Hinv[0, 2]) / w
    my = (u * Hinv[1, 0] + v * Hinv[1, 1] + Hinv[1, 2]) / w
    pattern = _plate(board, margin)
    behind = (w <= 0)  # the plane seen from behind the camera
    fine = cv2.remap(pattern, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)
    fine[behind] = BACKGROUND
    radiance = cv2.resize(fine, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return Sensor(camera.width, camera.height).expose(
        radiance, disturbance, bit_depth=8, rng=rng if rng is not None else np.random.default_rng(0)
    )


@lru_cache(maxsize=2)
def _plate(board: BoardSpec, margin_px: int) -> np.ndarray:
    """The printed pattern as radiance on its white plate, float32."""
    img = board.pattern_image(_PX_PER_SQUARE).astype(np.float32) / 255.0
    img = BLACK + (WHITE - BLACK) * img
    return cv2.copyMakeBorder(img, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=WHITE)


def board_views(
    camera: CameraModel,
    board: BoardSpec,
    count: int,
    *,
    rng: np.random.Generator,
    distance_mm: tuple[float, float] = (130.0, 190.0),
    tilt_deg: tuple[float, float] = (15.0, 40.0),
) -> list[np.ndarray]:
    """``count`` poses ``cam_T_board`` (4x4, mm) that keep the whole plate in the image.

    Tilts (about an in-plane axis of random direction) and image positions vary,
    as a careful capture does: corners spread over the image, rotations about
    more than one axis.
    """
    w_mm, h_mm = board.extent_mm
    outline = np.array([[-board.square_mm, -board.square_mm, 0], [w_mm + board.square_mm, -board.square_mm, 0],
                        [w_mm + board.square_mm, h_mm + board.square_mm, 0], [-board.square_mm, h_mm + board.square_mm, 0]])
    centre = T.translation(-w_mm / 2, -h_mm / 2, 0.0)
    views = []
    while len(views) < count:
        phi = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(*tilt_deg))
        spin = np.radians(rng.uniform(-20, 20))
        z = rng.uniform(*distance_mm)
        u = rng.uniform(0.2, 0.8) * camera.width
        v = rng.uniform(0.2, 0.8) * camera.height
        ray = np.linalg.solve(camera.K, [u, v, 1.0])
        place = T.translation(*(ray * z))
        cam_T_board = place @ T.rotation((np.cos(phi), np.sin(phi), 0.0), tilt) @ T.rot_z(spin) @ centre
        pts = T.apply(cam_T_board, outline)
        if np.any(pts[:, 2] <= 0):
            continue
        uv = camera.project(pts)
        if np.all((uv >= 0) & (uv < [camera.width - 1, camera.height - 1])):
            views.append(cam_T_board)
    return views


def robot_poses(
    cam_T_board: list[np.ndarray],
    *,
    base_T_cam: np.ndarray,
    tcp_T_board: np.ndarray,
    noise_mm: float = 0.0,
    noise_deg: float = 0.0,
    rng: np.random.Generator | None = None,
) -> list[np.ndarray]:
    """The robot's ``base_T_tcp`` (4x4, mm) that puts a tool-held board at each ``cam_T_board`` of a fixed camera.

    ``noise_mm`` / ``noise_deg``: Gaussian error per axis of the robot's reported
    pose (its absolute accuracy), applied in the tool frame.
    """
    out = []
    for c_T_b in cam_T_board:
        m = base_T_cam @ c_T_b @ T.invert(tcp_T_board)
        if noise_mm > 0 or noise_deg > 0:
            rv = np.radians(rng.normal(0.0, noise_deg, 3)) if noise_deg > 0 else np.zeros(3)
            err = T.rotation(rv, float(np.linalg.norm(rv))) if np.any(rv) else np.eye(4)
            err[:3, 3] = rng.normal(0.0, noise_mm, 3) if noise_mm > 0 else 0.0
            m = m @ err
        out.append(m)
    return out


# A plausible eye-to-hand cell: camera beside the robot looking at the tool; board 80 mm in front of the flange.
DEFAULT_BASE_T_CAM = T.translation(500.0, -200.0, 300.0) @ T.rot_x(np.radians(-110.0)) @ T.rot_z(np.radians(30.0))
DEFAULT_TCP_T_BOARD = T.translation(-44.0, -32.0, 80.0) @ T.rot_y(np.pi)


def write_capture(
    folder: str | Path,
    camera: CameraModel,
    board: BoardSpec,
    count: int,
    *,
    rng: np.random.Generator,
    base_T_cam: np.ndarray = DEFAULT_BASE_T_CAM,
    tcp_T_board: np.ndarray = DEFAULT_TCP_T_BOARD,
    disturbance: Disturbance = Disturbance(noise_sigma=2.0, blur_sigma_px=0.8),
    supersample: int = 3,
    show_progress: bool = False,
) -> dict:
    """A simulated calibration capture: ``view_NN.png`` and ``poses.csv`` (x,y,z mm, rx,ry,rz deg) in ``folder``.

    Returns the truth: {"images": [paths], "poses": path, "cam_T_board": [4x4], "base_T_tcp": [4x4]}.
    """
    from setup_tools.progress import progress

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    views = board_views(camera, board, count, rng=rng)
    robot = robot_poses(views, base_T_cam=base_T_cam, tcp_T_board=tcp_T_board)
    images = []
    for k, v in enumerate(progress(views, desc="rendering board views", enabled=show_progress)):
        path = folder / f"view_{k:02d}.png"
        cv2.imwrite(str(path), render_board(camera, board, v, supersample=supersample, disturbance=disturbance, rng=rng))
        images.append(path)
    lines = ["image,x,y,z,rx,ry,rz"]
    for path, m in zip(images, robot):
        rv = np.degrees(cv2.Rodrigues(m[:3, :3])[0].ravel())
        lines.append(",".join([path.name] + [f"{x:.6f}" for x in (*m[:3, 3], *rv)]))
    poses = folder / "poses.csv"
    poses.write_text("\n".join(lines) + "\n")
    return {"images": images, "poses": poses, "cam_T_board": views, "base_T_tcp": robot}
