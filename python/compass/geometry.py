"""Rotations in the conventions used throughout: quaternions (qx, qy, qz, qw), rotation matrices,
rotation vectors (axis times angle), and the NED body Euler angles of the built-in paths."""

from __future__ import annotations

import numpy as np

__all__ = ["matrix_to_quat", "matrix_to_rotvec", "quat_to_matrix", "quaternion_from_euler", "rotvec_to_matrix"]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (qx, qy, qz, qw) -> (..., 3, 3) rotations."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) quaternions (qx, qy, qz, qw)."""
    out = []
    for m in r:
        tr = np.trace(m)
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif m[1, 1] > m[2, 2]:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
        out.append(q)
    arr = np.array(out)
    return np.asarray(arr / np.linalg.norm(arr, axis=1, keepdims=True))


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) (Rodrigues)."""
    theta = np.linalg.norm(v, axis=1)
    k = np.where(theta[:, None] > 1e-12, v / np.maximum(theta, 1e-12)[:, None], 0.0)
    kx = np.zeros((len(v), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.asarray(np.eye(3) + s * kx + (1 - c) * kx @ kx)


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 3) rotation vectors."""
    out = np.zeros((len(r), 3))
    for i, m in enumerate(r):
        angle = np.arccos(np.clip((np.trace(m) - 1) / 2, -1, 1))
        if angle > 1e-9:
            axis = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / (2 * np.sin(angle))
            out[i] = axis * angle
    return out


def quaternion_from_euler(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Unit quaternions (qx, qy, qz, qw) of R = Rz(yaw) Ry(pitch) Rx(roll) (NED body axes)."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    q = np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )
    unit: np.ndarray = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return unit
