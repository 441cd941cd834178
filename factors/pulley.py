"""Eq 1 over swivelling exit pulleys, one factor per configuration with all its cables:
e_i = L_i(T, a_i, b_i; r_i, v_i) − (ρ_i + Δl_i), L_i = r_i β_i + ||B_i − A_i|| (factorgraph_cal.pulleys).

One m-dimensional CustomFactor per configuration (not one per cable): a single Python callback
computes every cable at once, vectorised. Jacobians, with t_i the unit direction of the straight part
from the leaving point A_i to B_i = t + R b_i (GTSAM's Pose3 tangent [ω, v]):
∂e_i/∂T = [−(t_iᵀR)[b_i]×, t_iᵀR], ∂e_i/∂a_i = −t_iᵀ, ∂e_i/∂β_i = 1 (β = −Δl), ∂e_i/∂b_i = t_iᵀR.
The radii r_i and axes v_i are constants here (held at their robot-file values).
"""
from __future__ import annotations

import gtsam
import numpy as np


def _skew_rows(b: np.ndarray) -> np.ndarray:
    """[b_i]× for every row of b (m, 3) → (m, 3, 3)."""
    S = np.zeros(b.shape + (3,))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -b[:, 2], b[:, 1], -b[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = b[:, 2], -b[:, 1], b[:, 0]
    return S


def pulley_configuration_factor(pose_key, anchor_keys, offset_keys, attachment_keys, rho, attachments, radii, axes, noise,
                                fixed_pose=None) -> gtsam.CustomFactor:
    """All m cables of one configuration over their pulleys, an m-dimensional residual.

    ``pose_key``: the configuration's Pose3, or None with ``fixed_pose`` = (P, R) held (WLS, §3.1.1).
    ``attachment_keys`` None: the attachments are the constants ``attachments`` (m, 3).
    ``radii`` (m,) and ``axes`` (m, 3): the pulleys (radius 0: a plain anchor point).
    """
    from factorgraph_cal.pulleys import pulley_geometry  # the pulley model: imported here to keep `factors` free of a cycle

    m = len(anchor_keys)
    rho = np.asarray(rho, float)
    fixed_b = np.asarray(attachments, float)
    fixed_bx = _skew_rows(fixed_b)
    radii, axes = np.asarray(radii, float), np.asarray(axes, float)
    pose_keys = [] if pose_key is None else [pose_key]
    keys = pose_keys + list(anchor_keys) + list(offset_keys) + (list(attachment_keys) if attachment_keys is not None else [])
    first_anchor = len(pose_keys)
    cables = np.arange(m)
    offset_jacobians = [np.eye(m)[:, i : i + 1].copy() for i in range(m)]  # ∂e/∂β_i: constant
    last = []  # [a, B, geometry] of the last call
    if fixed_pose is not None:
        P_fixed, R_fixed = np.asarray(fixed_pose[0], float), np.asarray(fixed_pose[1], float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H):
        if pose_key is None:
            P, R = P_fixed, R_fixed
        else:
            T = values.atPose3(pose_key)
            P, R = T.translation(), T.rotation().matrix()
        a = np.array([values.atPoint3(k) for k in anchor_keys])
        beta = np.array([values.atDouble(k) for k in offset_keys])
        b = fixed_b if attachment_keys is None else np.array([values.atPoint3(k) for k in attachment_keys])
        B = P + b @ R.T
        if last and np.array_equal(last[0], a) and np.array_equal(last[1], B):
            g = last[2]  # LM linearises where it last evaluated the error: the same geometry
        else:
            g = pulley_geometry(a, axes, radii, B)
            last[:] = [a, B, g]
        if H is not None:
            t = g.directions
            tR = t @ R
            if pose_key is not None:
                bx = fixed_bx if attachment_keys is None else _skew_rows(b)
                H[0] = np.concatenate([-np.einsum("mj,mjk->mk", tR, bx), tR], axis=1)
            Ha = np.zeros((m, m, 3))  # Ha[i] is ∂e/∂a_i: row i only
            Ha[cables, cables] = -t
            for i in range(m):
                H[first_anchor + i] = Ha[i]
                H[first_anchor + m + i] = offset_jacobians[i]
            if attachment_keys is not None:
                Hb = np.zeros((m, m, 3))
                Hb[cables, cables] = tR
                for i in range(m):
                    H[first_anchor + 2 * m + i] = Hb[i]
        return g.lengths + beta - rho

    return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), error)


class PulleyBatch:
    """The pulley factors of many configurations (free poses, constant attachments) evaluated at once.

    Python-driven LM uses it instead of one callback per factor: it reads the shared anchors and
    offsets once, computes every configuration's residuals and Jacobians in one vectorised pass, and
    returns exactly what ``graph.linearize`` / ``graph.error`` give for those factors (per cable, a
    1-row JacobianFactor on (pose, a_i, β_i), whitened by σ and reweighted like GTSAM's Robust noise
    model: rows of a configuration × sqrt(w(‖whitened residual‖))). Tested against the factors.
    """

    def __init__(self, factor_indices, pose_keys, anchor_keys, offset_keys, rho, attachments, radii, axes, noise_models):
        from factorgraph_cal.pulleys import pulley_geometry

        self._geometry = pulley_geometry
        self.factor_indices = list(factor_indices)
        """Indices of these factors in the graph (to be left out of its own linearisation)."""
        self.pose_keys, self.anchor_keys, self.offset_keys = list(pose_keys), list(anchor_keys), list(offset_keys)
        self.rho = np.asarray(rho, float)
        self.b = np.asarray(attachments, float)
        self.bx = _skew_rows(self.b)
        self.radii, self.axes = np.asarray(radii, float), np.asarray(axes, float)
        self.noise = list(noise_models)
        base = [nm.noise() if isinstance(nm, gtsam.noiseModel.Robust) else nm for nm in self.noise]
        self.sigma = np.array([float(nm.sigmas()[0]) for nm in base])
        """σ per configuration (isotropic)."""
        self.robust = [isinstance(nm, gtsam.noiseModel.Robust) for nm in self.noise]

    def _residuals(self, values: gtsam.Values, jacobians: bool):
        poses = [values.atPose3(k) for k in self.pose_keys]
        P = np.array([T.translation() for T in poses])
        R = np.array([T.rotation().matrix() for T in poses])
        a = np.array([values.atPoint3(k) for k in self.anchor_keys])
        beta = np.array([values.atDouble(k) for k in self.offset_keys])
        B = P[:, None, :] + np.einsum("nij,mj->nmi", R, self.b)
        g = self._geometry(a, self.axes, self.radii, B)
        e = g.lengths + beta - self.rho
        return (e, g.directions, R) if jacobians else (e, None, None)

    def error(self, values: gtsam.Values) -> float:
        """Σ over these factors of their error (robust loss of the whitened residual)."""
        e, _, _ = self._residuals(values, False)
        d2 = ((e / self.sigma[:, None]) ** 2).sum(axis=1)
        return float(sum(nm.loss(float(x)) for nm, x in zip(self.noise, d2)) if any(self.robust) else 0.5 * d2.sum())

    def add_linear(self, linear: gtsam.GaussianFactorGraph, values: gtsam.Values) -> None:
        """Add the whitened linearisation of these factors at ``values`` to ``linear``."""
        e, t, R = self._residuals(values, True)
        w = e / self.sigma[:, None]
        scale = 1 / self.sigma
        if any(self.robust):
            scale = scale * np.sqrt([nm.weight(wk) if r else 1.0 for nm, wk, r in zip(self.noise, w, self.robust)])
        tR = np.einsum("nmi,nij->nmj", t, R)
        J = np.concatenate([-np.einsum("nmj,mjk->nmk", tR, self.bx), tR], axis=2) * scale[:, None, None]
        Ja = -t * scale[:, None, None]
        bvec = -e * scale[:, None]
        unit = gtsam.noiseModel.Unit.Create(1)
        m = len(self.anchor_keys)
        for n, x in enumerate(self.pose_keys):
            for i in range(m):
                linear.add(gtsam.JacobianFactor(x, J[n, i][None], self.anchor_keys[i], Ja[n, i][None], self.offset_keys[i],
                                                np.array([[scale[n]]]), bvec[n, i : i + 1], unit))
