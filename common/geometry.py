"""Rotation helpers shared by every component.

Conventions (used on the wire and in datasets):
- Rotation matrices act on column vectors, R maps the end-effector frame into the base frame.
- The 6-D rotation representation (Zhou et al., 2019) is the first two *columns* of R,
  concatenated: ``rot6d = [R[:,0], R[:,1]]`` (x-axis then y-axis of the end-effector frame).
- Quaternions are ``(w, x, y, z)``, MuJoCo's order.

All functions are pure numpy and accept leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "quat_to_matrix",
    "matrix_to_quat",
    "rotation_error",
    "axis_angle_to_matrix",
]


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """Gram-Schmidt the two columns of ``r6`` (..., 6) into a rotation matrix (..., 3, 3)."""
    r6 = np.asarray(r6, dtype=np.float64)
    a1, a2 = r6[..., 0:3], r6[..., 3:6]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = a1 / np.maximum(n1, 1e-12)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2p / np.maximum(np.linalg.norm(a2p, axis=-1, keepdims=True), 1e-12)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    """First two columns of ``R`` (..., 3, 3) as (..., 6)."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) (..., 4) to rotation matrix (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) to unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    out = np.empty((Rf.shape[0], 4))
    for i, m in enumerate(Rf):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        out[i] = q if q[0] >= 0 else -q
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return out.reshape(*batch, 4)


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (..., 3) to matrix (..., 3, 3)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    k = v / np.maximum(theta, 1e-12)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    th = theta[..., None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def rotation_error(R_target: np.ndarray, R_current: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3), in the base frame, that takes ``R_current`` to ``R_target``."""
    Re = np.asarray(R_target) @ np.swapaxes(np.asarray(R_current), -1, -2)
    cos = np.clip((np.trace(Re, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    w = np.stack([Re[..., 2, 1] - Re[..., 1, 2], Re[..., 0, 2] - Re[..., 2, 0], Re[..., 1, 0] - Re[..., 0, 1]], -1)
    s = np.sin(theta)[..., None]
    small = s < 1e-6
    scale = np.where(small, 0.5, theta[..., None] / (2 * np.where(small, 1.0, s)))
    out = w * scale
    # Near pi the antisymmetric part vanishes; take the axis from the symmetric part instead.
    near_pi = theta > np.pi - 1e-3
    if np.any(near_pi):
        out = np.array(out, copy=True)
        flat_out, flat_Re = out.reshape(-1, 3), Re.reshape(-1, 3, 3)
        for i in np.flatnonzero(near_pi.reshape(-1)):
            B = (flat_Re[i] + flat_Re[i].T) / 2 + np.eye(3)  # = 2 k k^T when theta = pi
            col = B[:, int(np.argmax(np.diag(B)))]
            k = col / max(np.linalg.norm(col), 1e-12)
            sign = 1.0 if np.dot(k, flat_out[i]) >= 0 else -1.0
            flat_out[i] = sign * k * theta.reshape(-1)[i]
        out = flat_out.reshape(out.shape)
    return out
