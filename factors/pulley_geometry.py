"""Swivelling exit pulleys (CASPR's ``base_rotating_pulley``; Pott 2018, pulley kinematics).

Cable i enters its pulley at the fixed point F_i (the robot file's ``anchor``) running along the
swivel axis v_i. The pulley turns about that axis into the plane holding F_i, v_i and the platform
attachment B_i; its centre is C = F + r e with e the unit component of B − F perpendicular to v, so
F lies on the pulley circle. The cable wraps the angle β from F to the tangent point A and leaves
along the straight segment A→B:

    L = r β + sqrt(|B − C|² − r²)                                   (the cable length from F to B)

In the pulley plane (axes e, v, origin C) with w = B − C = (w_e, w_v), s = sqrt(|w|² − r²):
β = atan2(w_e, w_v) + atan2(r, s), A = C + r(−cos β e + sin β v), and the unit direction of the
straight part is t = (B − A)/s = sin β e + cos β v. The derivatives are those of a string on a
wheel: ∂L/∂B = tᵀ (the swivel angle is stationary by symmetry), ∂L/∂F = −tᵀ (a rigid shift of the
pulley and B leaves L unchanged), ∂L/∂r = β − sin β. With r = 0 everything reduces to eq 1:
L = |B − F| and t = (B − F)/|B − F|, whatever v.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class PulleyGeometry:
    """The cable path over swivelling pulleys, batched over leading axes (…, m)."""

    lengths: np.ndarray
    """L_i = r β + |B − A|, the cable length from the entry point F_i to B_i (m), shape (…, m)."""
    wrap: np.ndarray
    """β_i, the angle wrapped on the pulley from F_i to A_i (rad), shape (…, m)."""
    entry_points: np.ndarray
    """F_i, where the cables enter their pulleys (the anchors, base frame, m), shape (…, m, 3)."""
    radial: np.ndarray
    """e_i, unit vector from F_i toward the pulley centre, in the pulley plane ⊥ v_i, shape (…, m, 3)."""
    axes: np.ndarray
    """v_i, the unit swivel axes, shape (m, 3)."""
    radii: np.ndarray
    """r_i (m), shape (m,)."""

    @cached_property
    def directions(self) -> np.ndarray:
        """t_i = sin β e_i + cos β v_i, unit vector from the leaving
        point A_i to B_i, shape (…, m, 3): ∂L_i/∂B_i."""
        return np.sin(self.wrap)[..., None] * self.radial + np.cos(self.wrap)[..., None] * self.axes

    @property
    def radius_derivative(self) -> np.ndarray:
        """∂L_i/∂r_i = β − sin β, shape (…, m)."""
        return self.wrap - np.sin(self.wrap)

    @property
    def centres(self) -> np.ndarray:
        """C_i = F_i + r_i e_i, the pulley centres (base frame, m), shape (…, m, 3)."""
        return self.entry_points + self.radii[..., None] * self.radial

    @property
    def leaving_points(self) -> np.ndarray:
        """A_i = C_i + r_i (−cos β e_i + sin β v_i), where the
        cable leaves the pulley (m), shape (…, m, 3)."""
        r = self.radii[..., None]
        return self.centres + r * (
            -np.cos(self.wrap)[..., None] * self.radial + np.sin(self.wrap)[..., None] * self.axes
        )


def pulley_geometry(entry_points, axes, radii, attachments) -> PulleyGeometry:
    """The cable path from the entry points F (…, m, 3) along the unit axes v (m, 3) over pulleys of
    radii r (m,) to the attachment points B (…, m, 3), all in the base frame."""
    F = np.asarray(entry_points, float)
    v = np.asarray(axes, float)
    r = np.asarray(radii, float)
    B = np.asarray(attachments, float)
    d = B - F
    q = (d * v).sum(axis=-1)  # along the swivel axis
    d_perp = d - q[..., None] * v
    p = np.sqrt((d_perp * d_perp).sum(axis=-1))  # distance of B from the swivel axis
    on_axis = p < 1e-12
    if (
        on_axis.any()
    ):  # B on the axis: the pulley plane is undetermined; any direction perpendicular to v will do
        other = np.where(np.abs(v[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        fallback = np.broadcast_to(np.cross(v, other), d.shape)
        fallback = fallback / np.maximum(np.linalg.norm(fallback, axis=-1, keepdims=True), 1e-300)
        e = np.where(on_axis[..., None], fallback, d_perp / np.where(on_axis, 1.0, p)[..., None])
    else:
        e = d_perp / p[..., None]
    w_e = p - r
    s = np.sqrt(np.maximum(w_e * w_e + q * q - r * r, 0.0))
    psi = np.arctan2(w_e, q)
    psi[psi < -np.pi / 2] += 2 * np.pi  # branch cut behind the pulley: β runs smoothly through 180°
    beta = psi + np.arctan2(r, s)
    return PulleyGeometry(lengths=r * beta + s, wrap=beta, entry_points=F, radial=e, axes=v, radii=r)
