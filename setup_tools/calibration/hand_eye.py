"""Eye-to-hand calibration: a fixed camera, the board held by the robot's tool.

Unknowns: ``cam_T_base`` (the camera in the robot base) and ``tcp_T_board``
(the board on the tool).  Each view i gives ``cam_T_board_i`` (PnP) and the
robot's ``base_T_tcp_i``, with ``cam_T_board_i = cam_T_base @ base_T_tcp_i @ tcp_T_board``.
OpenCV's closed-form solvers (``calibrateHandEye`` on inverted robot poses, and
``calibrateRobotWorldHandEye``) each give a start; the one with the smallest
reprojection error is refined by least squares on the corner pixels of all
views together (the quantity the camera actually measures).

Robot pose file (one pose per image; in image order, or matched by file name
through an ``image`` column/key):

* CSV with a header row: ``image`` (optional), ``x,y,z`` (mm; ``x_m`` ... for
  metres) and ``rx,ry,rz`` (rotation vector, i.e. axis times angle, in deg;
  ``rx_rad`` ... for radians), or ``m00 .. m33`` (the 4x4 ``base_T_tcp`` row by row, mm).
* YAML: ``poses: [{image: view01.png, base_T_tcp: [[...4 rows...]]}, ...]`` (``image`` optional, mm).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.core import transforms as T
from service.core.camera_model import CameraModel
from service.core.config_schema import ListOf, Section, Value, load
from service.core.errors import UserError
from setup_tools.calibration.board import BoardSpec, Detection

MIN_POSES = 5
RECOMMENDED_POSES = 15
MIN_ROTATION_DEG = 5.0  # relative rotations below this carry no axis information
MIN_AXIS_SPREAD_DEG = 5.0  # rotation axes closer than this to one line are degenerate

_POSE_FILE_SCHEMA = Section(
    {
        "poses": ListOf(
            Section({"image": Value("str", None, "image file name"), "base_T_tcp": Value("matrix", doc="tool pose, 4x4, mm", length=4)}),
            min_items=1,
        )
    }
)
_HANDEYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
_ROBOT_WORLD_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


@dataclass(frozen=True)
class RobotPose:
    base_T_tcp: np.ndarray  # 4x4, mm
    image: str | None = None  # file name it belongs to, when the file says


def read_robot_poses(path: str | Path) -> list[RobotPose]:
    """Robot poses from a CSV or YAML file (formats: module docstring); raises UserError (one line)."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        rows = load(path, _POSE_FILE_SCHEMA)["poses"]
        out = []
        for i, r in enumerate(rows):
            m = np.asarray(r["base_T_tcp"], dtype=np.float64)
            if not T.is_rigid(m, atol=1e-4):
                raise UserError(f"{path}: poses[{i}].base_T_tcp: not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
            out.append(RobotPose(m, r["image"]))
        return out
    if path.suffix.lower() != ".csv":
        raise UserError(f"{path}: robot poses must be a .csv or .yaml file")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if len(rows) < 2:
        raise UserError(f"{path}: expected a header row and one row per pose")
    header = [c.strip().lower() for c in rows[0]]
    return [_csv_pose(path, n + 2, header, r) for n, r in enumerate(rows[1:])]


def _csv_pose(path: Path, line: int, header: list[str], row: list[str]) -> RobotPose:
    where = f"{path}:{line}"
    if len(row) != len(header):
        raise UserError(f"{where}: {len(row)} values, the header has {len(header)} columns")
    cells = dict(zip(header, (c.strip() for c in row)))
    image = cells.pop("image", None)
    try:
        values = {k: float(v) for k, v in cells.items()}
    except ValueError:
        bad = next(k for k, v in cells.items() if not _is_float(v))
        raise UserError(f"{where}: {bad}: expected a number, got '{cells[bad]}'") from None
    matrix = [f"m{i}{j}" for i in range(4) for j in range(4)]
    if all(k in values for k in matrix):
        m = np.array([values[k] for k in matrix]).reshape(4, 4)
        if not T.is_rigid(m, atol=1e-4):
            raise UserError(f"{where}: m00..m33 is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
        return RobotPose(m, image)
    pos, rot = [], []
    for axis in "xyz":
        pos.append(_with_unit(values, axis, {"": 1.0, "_mm": 1.0, "_m": 1000.0}, where))
        rot.append(_with_unit(values, "r" + axis, {"": 1.0, "_deg": 1.0, "_rad": np.degrees(1.0)}, where))
    rotvec = np.radians(rot)
    angle = float(np.linalg.norm(rotvec))
    m = T.rotation(rotvec, angle) if angle > 0 else np.eye(4)
    m[:3, 3] = pos
    return RobotPose(m, image)


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def _with_unit(values: dict, name: str, units: dict, where: str) -> float:
    for suffix, scale in units.items():
        if name + suffix in values:
            return values[name + suffix] * scale
    raise UserError(f"{where}: no column '{name}' (expected x,y,z [mm] and rx,ry,rz [deg rotation vector], or m00..m33)")


def match_poses(poses: list[RobotPose], images: list[str], *, source: str) -> list[np.ndarray]:
    """``base_T_tcp`` per image: by file name when the pose file names images, else by order."""
    named = [p.image for p in poses if p.image]
    if named and len(named) == len(poses):
        by_name = {Path(p.image).name: p.base_T_tcp for p in poses}
        lacking = [i for i in images if Path(i).name not in by_name]
        if lacking:
            raise UserError(f"{source}: no robot pose for {len(lacking)} image(s): {', '.join(Path(i).name for i in lacking[:5])}: "
                            "export a pose for every image")
        return [by_name[Path(i).name] for i in images]
    if len(poses) != len(images):
        raise UserError(
            f"{source}: {len(poses)} robot pose(s) for {len(images)} image(s): export one pose per image, "
            "in the order of the images (or name each pose's image in an 'image' column)"
        )
    return [p.base_T_tcp for p in poses]


@dataclass(frozen=True)
class PoseResidual:
    """One view: reprojection RMS of the solved chain (px), and how far PnP's board pose lies from it (mm, deg)."""

    name: str
    rms_px: float | None  # None: board not found, view not used
    translation_mm: float | None = None
    rotation_deg: float | None = None


@dataclass(frozen=True)
class HandEyeResult:
    base_T_cam: np.ndarray  # 4x4, mm
    tcp_T_board: np.ndarray  # 4x4, mm
    rms_px: float  # over all corners of the views used, after refinement
    start: str  # the closed-form method the refinement started from
    methods: dict  # method name -> reprojection RMS, px (closed forms and "refined")
    residuals: tuple[PoseResidual, ...]


def check_rotations(base_T_tcp: list[np.ndarray]) -> None:
    """Refuse robot motions that leave the hand-eye problem unsolvable (no rotation, or about one axis only)."""
    axes, largest = [], 0.0
    for i in range(len(base_T_tcp)):
        for j in range(i + 1, len(base_T_tcp)):
            rel = base_T_tcp[i][:3, :3].T @ base_T_tcp[j][:3, :3]
            rv = cv2.Rodrigues(rel)[0].ravel()
            angle = float(np.degrees(np.linalg.norm(rv)))
            largest = max(largest, angle)
            if angle > MIN_ROTATION_DEG:
                axes.append(rv / np.linalg.norm(rv))
    hint = "add poses that tilt the board by 15-40 deg about at least two different axes"
    if not axes:
        raise UserError(f"the robot poses barely rotate (at most {largest:.1f} deg apart): the camera pose cannot be solved: {hint}")
    a = np.array(axes)
    principal = np.linalg.eigh(a.T @ a)[1][:, -1]
    spread = float(np.degrees(np.arccos(np.clip(np.abs(a @ principal), 0, 1)).max()))
    if spread < MIN_AXIS_SPREAD_DEG:
        axis = ", ".join(f"{x:.2f}" for x in principal)
        raise UserError(f"all robot rotations are about one axis (tool frame [{axis}], within {spread:.1f} deg): "
                        f"the camera position along it cannot be solved: {hint}")


def calibrate_hand_eye(
    camera: CameraModel,
    board: BoardSpec,
    detections: list[Detection | None],
    base_T_tcp: list[np.ndarray],
    names: list[str],
    *,
    min_poses: int = MIN_POSES,
) -> HandEyeResult:
    """Solve ``base_T_cam`` and ``tcp_T_board`` (4x4, mm) from one detection and robot pose per image."""
    if board.kind == "chessboard" and (board.cols + board.rows) % 2 == 0:
        raise UserError(
            f"board {board.describe()}: a chessboard whose two ends look alike cannot tell the board's orientation: "
            "use a ChArUco board or a chessboard with an odd total of inner corners (e.g. 9x6)"
        )
    if len(detections) != len(base_T_tcp):
        raise UserError(f"{len(base_T_tcp)} robot pose(s) for {len(detections)} image(s): give one pose per image")
    used = [i for i, d in enumerate(detections) if d is not None]
    missing = [names[i] for i, d in enumerate(detections) if d is None]
    if len(used) < min_poses:
        where = f"; board not found in {', '.join(missing[:8])}" if missing else ""
        raise UserError(
            f"only {len(used)} robot pose(s) with the board in view, need >= {min_poses} ({RECOMMENDED_POSES} recommended){where}: "
            "capture more poses, keeping the whole board in the image"
        )
    robot = [base_T_tcp[i] for i in used]
    check_rotations(robot)
    obj = board.object_points()
    pts = [(obj[detections[i].ids], detections[i].pixels) for i in used]
    cam_T_board = [_pnp(camera, o, p) for o, p in pts]

    starts = _closed_forms(robot, cam_T_board)
    methods = {name: _rms(camera, pts, robot, c, t) for name, (c, t) in starts.items()}
    start = min(methods, key=methods.get)
    cam_T_base, tcp_T_board = _refine(camera, pts, robot, *starts[start])
    methods["refined"] = _rms(camera, pts, robot, cam_T_base, tcp_T_board)

    by_view = {}
    for k, i in enumerate(used):
        chain = cam_T_base @ robot[k] @ tcp_T_board
        err = T.invert(chain) @ cam_T_board[k]
        by_view[i] = PoseResidual(
            names[i],
            _rms(camera, [pts[k]], [robot[k]], cam_T_base, tcp_T_board),
            float(np.linalg.norm(chain[:3, 3] - cam_T_board[k][:3, 3])),
            _angle_deg(err),
        )
    residuals = tuple(by_view.get(i, PoseResidual(n, None)) for i, n in enumerate(names))
    return HandEyeResult(T.invert(cam_T_base), tcp_T_board, methods["refined"], start, methods, residuals)


def _angle_deg(a_T_b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(a_T_b[:3, :3])[0])))


def _to_matrix(rvec, tvec) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    m[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return m


def _pnp(camera: CameraModel, obj: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Board pose ``cam_T_board`` from one view (planar IPPE, then Levenberg-Marquardt)."""
    ok, r, t = cv2.solvePnP(obj, px, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise UserError("board pose could not be solved from a view: check the board spec matches the printed board")
    r, t = cv2.solvePnPRefineLM(obj, px, camera.K, camera.dist, r, t)
    return _to_matrix(r, t)


def _closed_forms(robot: list[np.ndarray], cam_T_board: list[np.ndarray]) -> dict:
    """Method name -> (cam_T_base, tcp_T_board) from each of OpenCV's closed-form solvers."""
    tcp_T_base = [T.invert(m) for m in robot]
    out = {}
    for name, method in _HANDEYE_METHODS.items():
        r, t = cv2.calibrateHandEye(
            [m[:3, :3] for m in tcp_T_base], [m[:3, 3:] for m in tcp_T_base],
            [m[:3, :3] for m in cam_T_board], [m[:3, 3:] for m in cam_T_board], method=method,
        )
        base_T_cam = _to_matrix(cv2.Rodrigues(r)[0], t)
        boards = [tb @ base_T_cam @ cb for tb, cb in zip(tcp_T_base, cam_T_board)]
        out[name] = (T.invert(base_T_cam), _mean_pose(boards))
    for name, method in _ROBOT_WORLD_METHODS.items():
        rw, tw, rg, tg = cv2.calibrateRobotWorldHandEye(
            [m[:3, :3] for m in cam_T_board], [m[:3, 3:] for m in cam_T_board],
            [m[:3, :3] for m in robot], [m[:3, 3:] for m in robot], method=method,
        )
        board_T_tcp = _to_matrix(cv2.Rodrigues(rw)[0], tw)
        out[name] = (_to_matrix(cv2.Rodrigues(rg)[0], tg), T.invert(board_T_tcp))
    return out


def _mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    """Chordal mean of rigid transforms (rotation by SVD projection, translation by average)."""
    u, _, vt = np.linalg.svd(sum(p[:3, :3] for p in poses))
    r = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = np.mean([p[:3, 3] for p in poses], axis=0)
    return m


def _residuals(camera, pts, robot, cam_T_base, tcp_T_board) -> np.ndarray:
    out = []
    for (obj, px), b_T_t in zip(pts, robot):
        chain = cam_T_base @ b_T_t @ tcp_T_board
        out.append((camera.project(T.apply(chain, obj)) - px).ravel())
    return np.concatenate(out)


def _rms(camera, pts, robot, cam_T_base, tcp_T_board) -> float:
    r = _residuals(camera, pts, robot, cam_T_base, tcp_T_board)
    return float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2))


def _refine(camera, pts, robot, cam_T_base, tcp_T_board):
    """Joint least squares on all corner pixels over (cam_T_base, tcp_T_board), 12 parameters."""
    from scipy.optimize import least_squares

    def unpack(x):
        return _to_matrix(x[0:3], x[3:6]), _to_matrix(x[6:9], x[9:12])

    def pack(a, b):
        return np.concatenate([cv2.Rodrigues(a[:3, :3])[0].ravel(), a[:3, 3], cv2.Rodrigues(b[:3, :3])[0].ravel(), b[:3, 3]])

    sol = least_squares(lambda x: _residuals(camera, pts, robot, *unpack(x)), pack(cam_T_base, tcp_T_board), method="lm", x_scale="jac")
    return unpack(sol.x)
