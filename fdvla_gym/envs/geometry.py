"""Small rigid-body helpers in numpy (quaternions are xyzw, like PyBullet)."""

from __future__ import annotations

import math

import numpy as np


def norm(v: np.ndarray) -> float:
    """Euclidean norm of a 1-D float array with ``np.linalg.norm``'s arithmetic (the square
    root of ``v.dot(v)``, so the same bits) without its dispatch; runs at the physics rate."""
    v = v.ravel(order="K")
    return math.sqrt(v.dot(v))


def row_norms(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=1)`` of a real 2-D array with its arithmetic (the square root of
    ``add.reduce(x * x, axis=1)``, so the same bits) without its dispatch."""
    return np.sqrt(np.add.reduce(x * x, axis=1))


def _scalars(v):
    """The entries of ``v`` for scalar arithmetic: Python floats for a float64 array (the same
    IEEE double operations as numpy's float64 scalars, without their overhead), else ``v``."""
    if isinstance(v, np.ndarray) and v.dtype == np.float64:
        return v.tolist()
    return v


def normalize_quat(q: np.ndarray) -> np.ndarray:
    n = norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q} cannot be normalised")
    q = q / n
    return q if q[3] >= 0 else -q


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = _scalars(a)
    bx, by, bz, bw = _scalars(b)
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    x, y, z, w = _scalars(q)
    return np.array([-x, -y, -z, w])


def quat_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    angle = norm(rotvec)
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = rotvec / angle
    s = np.sin(angle / 2)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, np.cos(angle / 2)])


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = normalize_quat(q)
    s = norm(q[:3])
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(s, q[3])
    return q[:3] / s * angle


def quat_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) rotating ``current`` onto ``target`` (world frame)."""
    return quat_to_axis_angle(quat_multiply(target, quat_conjugate(current)))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = _scalars(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 0.5 / np.sqrt(trace + 1.0)
        q = np.array(
            [(m[2, 1] - m[1, 2]) * s, (m[0, 2] - m[2, 0]) * s, (m[1, 0] - m[0, 1]) * s, 0.25 / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array(
            [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array(
            [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array(
            [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
        )
    return normalize_quat(q)


def pose_matrix(position: np.ndarray, quat: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(np.asarray(quat, dtype=float))
    t[:3, 3] = position
    return t


def rotation_angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle [rad] of the rotation between two quaternions."""
    return norm(quat_error(a, b))
