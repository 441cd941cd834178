"""Rotation conversions in numpy, batched: rotation vectors, matrices and scalar-first quaternions.

The same conventions and algorithms as scipy.spatial.transform.Rotation (from_rotvec, as_rotvec,
from_matrix, as_quat, from_quat), which the commands used before: importing scipy.spatial cost a
fresh `factorgraph-cal fk` or `calibrate` more than the command's own work.
tests/test_rotations.py checks every function against scipy. Shapes: a rotation vector (…, 3), a
matrix (…, 3, 3), a quaternion (…, 4) as (qw, qx, qy, qz).
"""

from __future__ import annotations

import numpy as np


def quaternion_to_matrix(q) -> np.ndarray:
    """R of the unit quaternion q = (qw, qx, qy, qz) (normalised first)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quaternion(R) -> np.ndarray:
    """The unit quaternion (qw, qx, qy, qz) of R: Shepperd's method as scipy uses it (the largest of the
    trace and the diagonal chooses the formula; not made canonical: qw may be negative)."""
    R = np.asarray(R, float)
    shape = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    diag = np.einsum("nii->ni", M)
    decision = np.concatenate([diag, diag.sum(axis=1, keepdims=True)], axis=1)
    choice = decision.argmax(axis=1)
    q = np.empty((len(M), 4))  # (x, y, z, w) while building, as scipy does
    t = choice == 3
    q[t, 0] = M[t, 2, 1] - M[t, 1, 2]
    q[t, 1] = M[t, 0, 2] - M[t, 2, 0]
    q[t, 2] = M[t, 1, 0] - M[t, 0, 1]
    q[t, 3] = 1 + decision[t, 3]
    for i in range(3):
        s = choice == i
        j, k = (i + 1) % 3, (i + 2) % 3
        q[s, i] = 1 - decision[s, 3] + 2 * M[s, i, i]
        q[s, j] = M[s, j, i] + M[s, i, j]
        q[s, k] = M[s, k, i] + M[s, i, k]
        q[s, 3] = M[s, k, j] - M[s, j, k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[:, [3, 0, 1, 2]].reshape(shape + (4,))


def rotvec_to_matrix(v) -> np.ndarray:
    """R = exp([v]×) of the rotation vector v = α u (through the quaternion, as scipy)."""
    v = np.asarray(v, float)
    angle = np.linalg.norm(v, axis=-1)
    small = angle <= 1e-3
    a = np.where(small, 1.0, angle)
    scale = np.where(small, 0.5 - angle**2 / 48 + angle**4 / 3840, np.sin(a / 2) / a)
    q = np.concatenate([np.cos(angle / 2)[..., None], scale[..., None] * v], axis=-1)
    return quaternion_to_matrix(q)


def matrix_to_rotvec(R) -> np.ndarray:
    """The rotation vector α u of R, with α in [0, π]."""
    q = matrix_to_quaternion(R)
    q = np.where(q[..., :1] < 0, -q, q)
    xyz = q[..., 1:]
    angle = 2 * np.arctan2(np.linalg.norm(xyz, axis=-1), q[..., 0])
    small = angle <= 1e-3
    a = np.where(small, 1.0, angle)
    scale = np.where(small, 2 + angle**2 / 12 + 7 * angle**4 / 2880, a / np.sin(a / 2))
    return scale[..., None] * xyz


def align_vectors(a, b) -> np.ndarray:
    """The rotation R minimising Σ_i ||a_i − R b_i||² (Kabsch, as scipy's Rotation.align_vectors(a, b))."""
    H = np.asarray(a, float).T @ np.asarray(b, float)  # Σ a_i b_iᵀ
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    return U @ np.diag([1.0, 1.0, d]) @ Vt
