"""Cable-length factors for eq 1: e = ||t + R b − a|| − (ρ + Δl).

The offset variable stores β = −Δl as a double, so that GTSAM's built-in
RangeFactorWithTransformBias3D, which computes ||(T ∘ T_b).t − a|| + β − ρ in C++, is exactly eq 1.
"""

from __future__ import annotations

import gtsam
import numpy as np


def offset_value(dl: float) -> float:
    """The stored value of the offset variable for an offset Δl (m)."""
    return -float(dl)


def offset_from_value(beta: float) -> float:
    """Δl from the stored offset variable."""
    return -float(beta)


def attachment_transform(attachment) -> gtsam.Pose3:
    """The body-to-attachment transform of the built-in factor: a translation by b_i."""
    return gtsam.Pose3(gtsam.Rot3(), np.asarray(attachment, float))


def cable_length_factor(
    pose_key, anchor_key, offset_key, rho: float, attachment, noise
) -> gtsam.NonlinearFactor:
    """Eq 1 between a configuration's Pose3, an anchor a_i (Point3) and an offset β_i, attachment b_i fixed
    (a 3-vector, or its attachment_transform to share one across configurations)."""
    body_T_b = attachment if isinstance(attachment, gtsam.Pose3) else attachment_transform(attachment)
    return gtsam.RangeFactorWithTransformBias3D(pose_key, anchor_key, offset_key, float(rho), noise, body_T_b)


def cable_length_factors(pose_key, anchor_keys, offset_keys, rho, attachments, noise) -> list:
    """cable_length_factor of each cable of one configuration: ``rho`` its m lengths (floats),
    ``attachments`` the cables' shared attachment_transforms (a graph has thousands of factors,
    and the Python around each constructor call costs as much as the call)."""
    return cable_length_factors_of([pose_key], anchor_keys, offset_keys, [rho], attachments, noise)


def cable_length_factors_of(pose_keys, anchor_keys, offset_keys, rho, attachments, noise) -> list:
    """cable_length_factors of many configurations, cable after cable within each: ``pose_keys`` (K),
    ``rho`` (K, m). One map over the C++ constructor: no Python frame per factor."""
    return list(cable_length_factor_stream(pose_keys, anchor_keys, offset_keys, rho, attachments, noise))


def cable_length_factor_stream(pose_keys, anchor_keys, offset_keys, rho, attachments, noise):
    """cable_length_factors_of as an iterator that makes each factor when it is asked for: a graph
    that adds them as they come frees each Python wrapper at once (graph.build_graph), rather than
    holding them all in a list."""
    from itertools import repeat

    m, K = len(anchor_keys), len(pose_keys)
    keys = np.repeat(np.asarray(pose_keys, np.uint64), m).tolist()  # each configuration's pose key, m times
    lengths = np.asarray(rho, float).reshape(K * m).tolist()
    return map(
        gtsam.RangeFactorWithTransformBias3D,
        keys,
        list(anchor_keys) * K,
        list(offset_keys) * K,
        lengths,
        repeat(noise),
        list(attachments) * K,
    )


def _unit(v):
    n = np.linalg.norm(v)
    return v / n, n


def cable_length_attachment_factor(
    pose_key, anchor_key, offset_key, attachment_key, rho: float, noise
) -> gtsam.CustomFactor:
    """Eq 1 with the attachment b_i a variable too. Jacobians (GTSAM's Pose3 tangent [ω, v]):
    ∂e/∂T = [−(uᵀR)[b]×, uᵀR], ∂e/∂a = −uᵀ, ∂e/∂β = 1, ∂e/∂b = uᵀR."""
    rho = float(rho)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H):
        T = values.atPose3(pose_key)
        a = values.atPoint3(anchor_key)
        b = values.atPoint3(attachment_key)
        R = T.rotation().matrix()
        u, length = _unit(T.translation() + R @ b - a)
        if H is not None:
            uR = (u @ R)[None, :]
            bx = np.array([[0, -b[2], b[1]], [b[2], 0, -b[0]], [-b[1], b[0], 0]])
            H[0] = np.hstack([-uR @ bx, uR])
            H[1] = -u[None, :]
            H[2] = np.ones((1, 1))
            H[3] = uR
        return np.array([length + values.atDouble(offset_key) - rho])

    return gtsam.CustomFactor(
        noise, gtsam.KeyVector([pose_key, anchor_key, offset_key, attachment_key]), error
    )


def fixed_pose_configuration_factor(
    anchor_keys, offset_keys, attachment_keys, position, rotation, rho, attachments, noise
) -> gtsam.CustomFactor:
    """All m cables of one configuration whose pose is held at a measured value (WLS, §3.1.1).

    One m-dimensional residual, so that ``noise`` can carry the full Σ_F = σ_ρ² I + J_M Σ_M J_Mᵀ.
    ``attachment_keys`` None: the attachments are the constants ``attachments``.
    """
    m = len(anchor_keys)
    P = np.asarray(position, float)
    R = np.asarray(rotation, float)
    rho = np.asarray(rho, float)
    fixed_b = np.asarray(attachments, float)
    keys = (
        list(anchor_keys) + list(offset_keys) + (list(attachment_keys) if attachment_keys is not None else [])
    )

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H):
        a = np.array([values.atPoint3(k) for k in anchor_keys])
        beta = np.array([values.atDouble(k) for k in offset_keys])
        b = fixed_b if attachment_keys is None else np.array([values.atPoint3(k) for k in attachment_keys])
        v = P + b @ R.T - a
        length = np.linalg.norm(v, axis=1)
        u = v / length[:, None]
        if H is not None:
            uR = u @ R
            for i in range(m):
                Ha = np.zeros((m, 3))
                Ha[i] = -u[i]
                H[i] = Ha
                Hl = np.zeros((m, 1))
                Hl[i, 0] = 1.0
                H[m + i] = Hl
                if attachment_keys is not None:
                    Hb = np.zeros((m, 3))
                    Hb[i] = uR[i]
                    H[2 * m + i] = Hb
        return length + beta - rho

    return deduplicated_factor(noise, keys, error)


def deduplicated_factor(noise, keys, error) -> gtsam.CustomFactor:
    """A CustomFactor on the distinct keys of ``keys`` (cables that share a point give its key twice):
    ``error`` fills one Jacobian per position of ``keys``, and a key's Jacobian is the sum of its
    positions' (the residual depends on the one variable through each cable). GTSAM's factors take
    each key once."""
    unique = list(dict.fromkeys(keys))
    if len(unique) == len(keys):
        return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), error)
    positions = [[p for p, k in enumerate(keys) if k == u] for u in unique]

    def merged(this, values, H):
        if H is None:
            return error(this, values, None)
        full = [None] * len(keys)
        e = error(this, values, full)
        for j, where in enumerate(positions):
            H[j] = full[where[0]] if len(where) == 1 else sum(full[p] for p in where)
        return e

    return gtsam.CustomFactor(noise, gtsam.KeyVector(unique), merged)
