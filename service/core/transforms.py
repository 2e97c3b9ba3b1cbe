"""Rigid transforms as 4x4 float64 arrays named ``a_T_b`` (maps points of frame b into frame a).

Angles are radians here; convert at the interfaces.  The stable grasp
(DESIGN: frames) is ``g_T_obj(dx, dy, dtheta) = Trans(dx, dy, 0) @ Rot_z(dtheta) @ g_T_obj_nominal``.
"""

from __future__ import annotations

import numpy as np


def translation(x: float, y: float, z: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def rotation(axis, angle_rad: float) -> np.ndarray:
    """Rotation about a unit ``axis`` (3,) through the origin (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if n == 0:
        raise ValueError("rotation axis must be non-zero")
    a = a / n
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.eye(4)
    t[:3, :3] = np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)
    return t


def rot_x(angle_rad: float) -> np.ndarray:
    return rotation((1.0, 0.0, 0.0), angle_rad)


def rot_y(angle_rad: float) -> np.ndarray:
    return rotation((0.0, 1.0, 0.0), angle_rad)


def rot_z(angle_rad: float) -> np.ndarray:
    return rotation((0.0, 0.0, 1.0), angle_rad)


def invert(a_T_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, without a general matrix inverse."""
    r = a_T_b[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ a_T_b[:3, 3]
    return out


def apply(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points of frame b into frame a."""
    p = np.asarray(points_b, dtype=np.float64)
    return p @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def rotate_vectors(a_T_b: np.ndarray, vectors_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) direction vectors of frame b into frame a (no translation)."""
    return np.asarray(vectors_b, dtype=np.float64) @ a_T_b[:3, :3].T


def in_hand_offset(dx_mm, dy_mm, dtheta_rad) -> np.ndarray:
    """The 3-DOF slip on the grasp manifold: ``Trans(dx, dy, 0) @ Rot_z(dtheta)`` in the grasp frame,
    so that ``g_T_obj = in_hand_offset(dx, dy, dtheta) @ g_T_obj_nominal``.  Scalars give (4, 4), arrays
    of one shape S give (*S, 4, 4) (the matcher builds four per fit step).  Written out: it runs per
    projection; ``in_hand_params`` is its inverse."""
    dx, dy, th = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (dx_mm, dy_mm, dtheta_rad)))
    c, s = np.cos(th), np.sin(th)
    out = np.zeros(th.shape + (4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 3] = c, -s, dx
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 3] = s, c, dy
    out[..., 2, 2], out[..., 3, 3] = 1.0, 1.0
    return out


def in_hand_params(offset: np.ndarray) -> tuple[float, float, float]:
    """(dx mm, dy mm, dtheta rad) of an in-hand offset ``in_hand_offset`` made (its planar part: the
    translation's x, y and the turn about z)."""
    return float(offset[0, 3]), float(offset[1, 3]), float(np.arctan2(offset[1, 0], offset[0, 0]))


def look_at(eye, target, up) -> np.ndarray:
    """``cam_T_world`` for an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``.

    ``up`` is the world direction that should appear upwards in the image.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    y = -np.asarray(up, dtype=np.float64)
    y = y - z * (y @ z)
    ny = np.linalg.norm(y)
    if ny < 1e-9:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    y /= ny
    x = np.cross(y, z)
    world_T_cam = np.eye(4)
    world_T_cam[:3, :3] = np.column_stack([x, y, z])
    world_T_cam[:3, 3] = eye
    return invert(world_T_cam)


def is_rigid(t: np.ndarray, atol: float = 1e-6) -> bool:
    """True for a 4x4 proper rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (4, 4):
        return False
    r = t[:3, :3]
    return (
        np.allclose(r @ r.T, np.eye(3), atol=atol)
        and abs(np.linalg.det(r) - 1.0) < atol
        and np.allclose(t[3], (0, 0, 0, 1), atol=atol)
    )
