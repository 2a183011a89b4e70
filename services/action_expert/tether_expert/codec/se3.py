"""Pure-numpy rotation / rigid-transform math of the embodiment codec (MODEL.md sections 2, 3).

Conventions (the same everywhere in tether):
- R_a_b / T_a_b map b-frame coordinates into frame a (p_a = R_a_b p_b + t_a_b).
- Quaternions are Hamilton, scalar first (w, x, y, z), like tether.v1.Quaternion.
- 6D rotation = the first two columns of R, column after column: (R00, R10, R20, R01, R11, R21).
- Rotation vectors are axis * angle with angle in [0, pi].

Every function accepts a leading batch shape (..., 3, 3) / (..., 4, 4) so that a whole chunk
is converted in one call; nothing here knows about robots, so it is unit tested on its own.
"""

from __future__ import annotations

import numpy as np

# Below this angle the closed forms divide by ~0; their Taylor series are exact to float64 there.
_SMALL_ANGLE = 1e-6


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3)."""
    rv = np.asarray(rv, dtype=np.float64)
    theta = np.linalg.norm(rv, axis=-1)[..., None, None]
    k = skew(rv)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    # sin(t)/t and (1-cos t)/t^2 with their series where t is tiny.
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a * k + b * (k @ k)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: pick the largest of (w, x, y, z) as the pivot, so the result stays accurate
    near 180-degree rotations where the trace-based formula loses all precision.
    """
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    pivot = np.argmax(cand, axis=-1)
    q = np.empty(r.shape[:-2] + (4,))
    # Each branch is evaluated for all elements (cheap) and selected by the pivot.
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    q0 = np.stack([0.25 * s0, (r[..., 2, 1] - r[..., 1, 2]) / s0,
                   (r[..., 0, 2] - r[..., 2, 0]) / s0, (r[..., 1, 0] - r[..., 0, 1]) / s0], -1)
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2.0
    q1 = np.stack([(r[..., 2, 1] - r[..., 1, 2]) / s1, 0.25 * s1,
                   (r[..., 0, 1] + r[..., 1, 0]) / s1, (r[..., 0, 2] + r[..., 2, 0]) / s1], -1)
    s2 = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)) * 2.0
    q2 = np.stack([(r[..., 0, 2] - r[..., 2, 0]) / s2, (r[..., 0, 1] + r[..., 1, 0]) / s2,
                   0.25 * s2, (r[..., 1, 2] + r[..., 2, 1]) / s2], -1)
    s3 = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)) * 2.0
    q3 = np.stack([(r[..., 1, 0] - r[..., 0, 1]) / s3, (r[..., 0, 2] + r[..., 2, 0]) / s3,
                   (r[..., 1, 2] + r[..., 2, 1]) / s3, 0.25 * s3], -1)
    q = np.choose(pivot[..., None], [q0, q1, q2, q3])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion (w, x, y, z), normalized here -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) rotation vector, angle in [0, pi]; goes through the quaternion
    because that is well conditioned at every angle (the arccos(trace) route is not near 0 and pi)."""
    q = matrix_to_quat(r)
    w = q[..., 0]
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(n, w)
    small = n < _SMALL_ANGLE
    # angle / n -> 2 / w as n -> 0 (w -> 1).
    scale = np.where(small, 2.0 / np.maximum(w, 1e-300), angle / np.where(small, 1.0, n))
    return v * scale[..., None]


def matrix_to_rot6d(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): first column then second column of R."""
    r = np.asarray(r, dtype=np.float64)
    return np.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


def rot6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt, so a network's non-orthonormal output still maps
    to the nearest-in-spirit rotation (Zhou et al. 2019)."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2p / np.linalg.norm(a2p, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def make_transform(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3) -> (..., 4, 4)."""
    r = np.asarray(r, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    out = np.zeros(batch + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def invert_transform(t: np.ndarray) -> np.ndarray:
    """Rigid inverse (..., 4, 4): [R^T, -R^T p]."""
    t = np.asarray(t, dtype=np.float64)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    return make_transform(rt, -(rt @ t[..., :3, 3:4])[..., 0])


def rotation_angle_between(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between two (batches of) rotations."""
    rel = np.swapaxes(np.asarray(r_a, dtype=np.float64), -1, -2) @ np.asarray(r_b, dtype=np.float64)
    return np.linalg.norm(matrix_to_rotvec(rel), axis=-1)


def encode_camera_delta(t_base_e: np.ndarray, t_base_target: np.ndarray,
                        r_base_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MODEL.md section 3: the pose of e* relative to e, expressed in camera axes.

    t_base_e: (4, 4) end effector at observation time; t_base_target: (..., 4, 4) desired e*;
    r_base_c: (3, 3) reference-camera rotation at observation time (identity = base-frame deltas).
    Returns (rotvec (..., 3), translation (..., 3)):
        rotation    = R_c_e . R_e_e* . R_e_c
        translation = R_c_e . t_e_e*
    Only the camera's rotation matters: its position cancels in a relative displacement.
    """
    r_base_e = np.asarray(t_base_e, dtype=np.float64)[:3, :3]
    t_base_target = np.asarray(t_base_target, dtype=np.float64)
    r_c_e = np.asarray(r_base_c, dtype=np.float64).T @ r_base_e
    r_e_target = r_base_e.T @ t_base_target[..., :3, :3]
    t_e_target = (r_base_e.T @ (t_base_target[..., :3, 3] - t_base_e[:3, 3])[..., None])[..., 0]
    rot = r_c_e @ r_e_target @ r_c_e.T
    trans = (r_c_e @ t_e_target[..., None])[..., 0]
    return matrix_to_rotvec(rot), trans


def decode_camera_delta(t_base_e: np.ndarray, rotvec: np.ndarray, translation: np.ndarray,
                        r_base_c: np.ndarray) -> np.ndarray:
    """Inverse of encode_camera_delta with the same observation-time extrinsics:
    R_e_e* = R_e_c . rotation . R_c_e, t_e_e* = R_e_c . translation, T_base_e* = T_base_e . T_e_e*.
    Returns (..., 4, 4)."""
    t_base_e = np.asarray(t_base_e, dtype=np.float64)
    r_c_e = np.asarray(r_base_c, dtype=np.float64).T @ t_base_e[:3, :3]
    r_e_target = r_c_e.T @ rotvec_to_matrix(rotvec) @ r_c_e
    t_e_target = (r_c_e.T @ np.asarray(translation, dtype=np.float64)[..., None])[..., 0]
    return t_base_e @ make_transform(r_e_target, t_e_target)
