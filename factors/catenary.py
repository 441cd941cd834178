"""Irvine's elastic catenary (Irvine 1981, *Cable Structures* §2.3), solved for many cables at once,
and the sag term it adds to a cable's length in the calibration model.

A cable of unstretched length L0, weight w per unstretched length (N/m) and axial stiffness EA (N)
hangs from A to B, gravity along −z of the base frame (as the tension distribution's platform
weight). (f_x, f_z) is the tension at B, τ = hypot(f_x, f_z), along the cable's tangent at B pointing
away from A; f_x > 0 is constant along the cable, the vertical component is u_2 = f_z at B and
u_1 = f_z − w L0 at A, h_j = sqrt(f_x² + u_j²). B relative to A (horizontal span x, rise z) is

    x = f_x L0/EA + (f_x/w) [asinh(u_2/f_x) − asinh(u_1/f_x)]
    z = (f_z L0 − w L0²/2)/EA + (h_2 − h_1)/w                                   (Irvine's eqs)

written here without the cancellation of their differences divided by w (u_2 − u_1 = w L0 exactly),
so that w → 0 gives the straight elastic cable L0 (1 + τ/EA) = |B − A| to rounding.

``solve_irvine``: given the chord (X, Z), the tension τ at B, w and EA, Newton's method on the two
equations x = X, z = Z in the unknowns (θ, L0), f = τ (cos θ, sin θ), started from the straight
elastic cable's L0 = |AB|/(1 + τ/EA) and the parabolic cable's θ (f_z = f_x Z/X + w L0/2, f_x ≈ τ X/|AB|):
two or three iterations to 1e-10 of the chord, then one more (to rounding; RELATIVE_TOLERANCE). The
same 2×2 Jacobian J, at the solution, gives the implicit derivatives of L0 (J⁻¹ applied to the
equations' derivatives in X, Z, τ, EA).

The sag term (``sag_terms``): a cable's residual with the stretch s = 1 + τ/EA is
e = L_geo + c − (ρ + Δl) s with c = s L0(chord, τ) − |chord|: the unstretched length of the
sagging cable over the chord, rescaled by s, in place of the straight cable's. c → 0 as w → 0, so
the elastic model is the w = 0 case. c is mostly positive (a sagging cable needs more cable than the
chord) but can be negative on a steep hanging cable: its upper part carries the weight below it, so it
is stretched more than τ at B says (vertical: c = −w L0²/(2EA)).

Failure is a flag, not NaN: a tension too low to hold the cable's own weight over the span (a slack
cable) has no catenary, and Newton's method then does not converge (``IrvineSolution.converged``);
``sag_terms`` raises CatenaryError naming the cable. A vertical chord (X = 0) is the limit of X → 0
(the horizontal span is clamped to 1e-9 of the chord; its derivative in X is 0 there by symmetry).
Plain numpy: the calibrate path imports no scipy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_ITERATIONS = 60
RELATIVE_TOLERANCE = 1e-10
"""Once every end-position mismatch is below this fraction of its chord, Newton takes one more step
(quadratic convergence: to rounding) on every cable and stops. Every cable takes every step, so L0 is
a smooth function of the chord and tension (no cable frozen at a tolerance: an optimiser on top sees
no jumps)."""
ACCEPT_TOLERANCE = 1e-9
"""A solution is accepted (converged) when its end-position mismatch is below this fraction of the chord."""
VERTICAL = 1e-9
"""Horizontal spans below this fraction of the chord are taken as this (the vertical limit)."""


class CatenaryError(ValueError):
    """The elastic catenary has no solution for a cable (slack: its tension cannot hold its weight)."""


@dataclass(frozen=True)
class IrvineSolution:
    """Irvine's elastic catenary of each cable, with the derivatives of its unstretched length."""

    unstretched: np.ndarray
    """L0, the unstretched length of the cable that spans the chord under the tension τ at B (m)."""
    horizontal_force: np.ndarray
    """f_x, the horizontal tension component, constant along the cable (N)."""
    vertical_force: np.ndarray
    """f_z, the vertical tension component at B (N), positive when the cable leaves B upward."""
    d_span: np.ndarray
    """∂L0/∂X (X: the horizontal span)."""
    d_rise: np.ndarray
    """∂L0/∂Z (Z: the rise of B above A)."""
    d_tension: np.ndarray
    """∂L0/∂τ (m/N), τ the tension at B."""
    d_stiffness: np.ndarray
    """∂L0/∂EA (m/N)."""
    converged: np.ndarray
    """The end position matches the chord to ACCEPT_TOLERANCE of its length (bool)."""


def irvine_ends(fx, fz, L0, w, EA):
    """(x, z) of B relative to A and their partial derivatives in (f_x, f_z, L0) (module docstring):
    a tuple x, z, x_fx, x_fz, x_L, z_fx, z_fz, z_L, elementwise (broadcast). w > 0, f_x > 0; EA may be inf."""
    fx, fz, L0, w, EA = (np.asarray(v, float) for v in (fx, fz, L0, w, EA))
    u2, u1 = fz, fz - w * L0
    h2, h1 = np.hypot(fx, u2), np.hypot(fx, u1)
    same = u1 * u2 > 0  # the asinh difference and g(u) = u/h differences cancel: rewritten
    everywhere = bool(np.all(same))
    a, b = u2 / fx, u1 / fx
    # asinh a − asinh b = asinh((a² − b²)/d), d = (a h1 + b h2)/f_x, a − b = w L0/f_x
    d = (a * h1 + b * h2) / fx if everywhere else np.where(same, (a * h1 + b * h2) / fx, 1.0)
    q = (a - b) * (a + b) / d
    small = np.abs(q) < 1e-4
    q_safe = np.where(small, 1.0, q)
    x_sag = L0 * (a + b) / d * np.where(small, 1 - q * q / 6, np.arcsinh(q_safe) / q_safe)
    den = u2 * h1 + u1 * h2 if everywhere else np.where(same, u2 * h1 + u1 * h2, 1.0)
    G = fx * fx * L0 * (u2 + u1) / (den * h1 * h2)  # (u_2/h_2 − u_1/h_1)/w without the cancellation
    if (
        not everywhere
    ):  # opposite signs (the cable's low point inside the span): the differences do not cancel
        w_safe = np.where(w > 0, w, 1.0)
        x_sag = np.where(same, x_sag, fx / w_safe * (np.arcsinh(a) - np.arcsinh(b)))
        G = np.where(same, G, (u2 / h2 - u1 / h1) / w_safe)
    x = fx * L0 / EA + x_sag
    z = (fz * L0 - w * L0**2 / 2) / EA + L0 * (u2 + u1) / (h2 + h1)
    K = -L0 * (u1 + u2) / ((h1 + h2) * h1 * h2)  # (1/h_2 − 1/h_1)/w without the cancellation
    x_fz = fx * K
    return x, z, L0 / EA + x_sag / fx - G, x_fz, fx / EA + fx / h1, x_fz, L0 / EA + G, u1 / EA + u1 / h1


def solve_irvine(span, rise, tension, weight, stiffness) -> IrvineSolution:
    """The elastic catenary over horizontal spans X ≥ 0 and rises Z (B above A, m) under the tensions τ
    at B (N), cable weights w > 0 (N/m) and stiffness EA (N), elementwise (broadcast), by Newton's
    method from the straight elastic cable (module docstring)."""
    X, Z, tau, w, EA = np.broadcast_arrays(
        *(np.asarray(v, float) for v in (span, rise, tension, weight, stiffness))
    )
    shape = X.shape
    X, Z, tau, w, EA = (v.ravel() for v in (X, Z, tau, w, EA))
    chord = np.hypot(X, Z)
    vertical = X <= VERTICAL * chord
    X = np.maximum(X, VERTICAL * chord)
    L0 = chord / (1 + tau / EA)
    limit = np.pi / 2 - 1e-12
    # the parabolic cable: the mean vertical force is along the chord, and B's exceeds it by half the weight
    theta = np.clip(np.arctan2(Z / X + w * L0 * chord / (2 * tau * X), 1.0), -limit, limit)
    last = False
    for iteration in range(MAX_ITERATIONS + 1):
        fx, fz = tau * np.cos(theta), tau * np.sin(theta)
        x, z, x_fx, x_fz, x_L, z_fx, z_fz, z_L = irvine_ends(fx, fz, L0, w, EA)
        rx, rz = x - X, z - Z
        x_t, z_t = -fz * x_fx + fx * x_fz, -fz * z_fx + fx * z_fz  # ∂/∂θ
        det = x_t * z_L - x_L * z_t
        if last or iteration == MAX_ITERATIONS:
            break
        last = bool(
            (np.maximum(np.abs(rx), np.abs(rz)) <= RELATIVE_TOLERANCE * chord).all()
        )  # then one more step
        ok = np.abs(det) > 0
        det = np.where(ok, det, 1.0)
        d_theta = np.clip(
            -(z_L * rx - x_L * rz) / det, -0.3, 0.3
        )  # a damped step: θ inside (−π/2, π/2), L0 positive
        d_L = np.maximum(-(-z_t * rx + x_t * rz) / det, -0.5 * L0)
        theta = np.where(ok, np.clip(theta + d_theta, -limit, limit), theta)
        L0 = np.where(ok, L0 + d_L, L0)
    converged = np.maximum(np.abs(rx), np.abs(rz)) <= ACCEPT_TOLERANCE * chord
    det = np.where(det != 0, det, np.inf)
    # implicit derivatives: J (dθ, dL0) = (dX, dZ) − (x_p, z_p) dp; the L0 row of J⁻¹ is (−z_t, x_t)/det
    dL_dX, dL_dZ = -z_t / det, x_t / det
    x_tau, z_tau = (fx * x_fx + fz * x_fz) / tau, (fx * z_fx + fz * z_fz) / tau
    x_ea, z_ea = -fx * L0 / EA**2, -(fz * L0 - w * L0**2 / 2) / EA**2
    dL_dtau = -(dL_dX * x_tau + dL_dZ * z_tau)
    dL_dea = -(dL_dX * x_ea + dL_dZ * z_ea)
    dL_dX = np.where(vertical, 0.0, dL_dX)  # the vertical limit: L0 is even in X
    out = (L0, fx, fz, dL_dX, dL_dZ, dL_dtau, dL_dea)
    return IrvineSolution(*(v.reshape(shape) for v in out), converged=converged.reshape(shape))


@dataclass(frozen=True)
class Sag:
    """The sag terms c = s L0 − |D| of cables over chords D (module docstring), with their derivatives;
    batched over leading axes (…, m). Zero where a cable has no weight."""

    terms: np.ndarray
    """c (m), shape (…, m)."""
    gradient: np.ndarray
    """∂c/∂D, shape (…, m, 3): ∂c/∂B for the chord's end B, and −∂c/∂A for its start A."""
    d_tension: np.ndarray
    """∂c/∂τ (m/N), shape (…, m)."""
    d_stiffness: np.ndarray
    """∂c/∂EA (m/N), shape (…, m)."""
    unstretched: np.ndarray
    """L0, the catenary's unstretched length over the chord (m), shape (…, m)."""
    converged: np.ndarray
    """The catenary was found (bool, shape (…, m)); where not
    (strict=False only), c and its derivatives are 0."""


def sag_terms(chords, tensions, weights, stiffness, strict: bool = True) -> Sag:
    """The sag terms of cables over the chords D = B − A (…, m, 3) (base frame, gravity along −z)
    under the tensions τ at B (…, m) (N), with weights w = μ g (m,) (N/m) and stiffness EA (m,) (N).
    Raises CatenaryError where a cable has no catenary (slack: its tension cannot carry its weight);
    ``strict`` False: flags it in Sag.converged instead (FK's restarts from far-off poses)."""
    D = np.asarray(chords, float)
    shape = D.shape[:-1]
    tau = np.broadcast_to(np.asarray(tensions, float), shape)
    w = np.broadcast_to(np.asarray(weights, float), shape)
    EA = np.broadcast_to(np.asarray(stiffness, float), shape)
    chord = np.linalg.norm(D, axis=-1)
    X = np.hypot(D[..., 0], D[..., 1])
    terms, d_tau, d_ea = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    L0 = chord / (1 + tau / EA)
    gradient = np.zeros(D.shape)
    converged = np.ones(shape, bool)
    heavy = w > 0
    if not strict:
        converged = ~(heavy & ~(tau > 0))
        heavy = heavy & converged
    if heavy.any():
        bad = heavy & ~(tau > 0)
        if bad.any():
            raise CatenaryError(
                _where(bad, shape)
                + f": a cable tension of {tau[bad][0]:g} N cannot carry the cable's weight "
                "(the catenary needs a positive tension)"
            )
        sol = solve_irvine(X[heavy], D[..., 2][heavy], tau[heavy], w[heavy], EA[heavy])
        if not strict and not sol.converged.all():
            converged[heavy] = sol.converged
            keep = np.flatnonzero(sol.converged)
            sol = IrvineSolution(*(getattr(sol, f)[keep] for f in IrvineSolution.__dataclass_fields__))
            heavy = heavy & converged
        if not sol.converged.all():
            bad = np.zeros(shape, bool)
            bad[heavy] = ~sol.converged
            k = np.argmax(bad.ravel())
            raise CatenaryError(
                _where(bad, shape) + f": no elastic catenary spans {chord.ravel()[k]:.4g} m under "
                f"{tau.ravel()[k]:.4g} N at the platform with {w.ravel()[k]:.4g} N/m of cable weight "
                "(the cable would be slack)"
            )
        s = 1 + tau[heavy] / EA[heavy]
        L0[heavy] = sol.unstretched
        terms[heavy] = s * sol.unstretched - chord[heavy]
        d_tau[heavy] = sol.unstretched / EA[heavy] + s * sol.d_tension
        d_ea[heavy] = -tau[heavy] * sol.unstretched / EA[heavy] ** 2 + s * sol.d_stiffness
        Dh = D[heavy]
        horizontal = Dh[:, :2] / np.where(X[heavy] > 0, X[heavy], 1.0)[:, None]
        g = np.zeros(Dh.shape)
        g[:, :2] = (s * sol.d_span)[:, None] * horizontal
        g[:, 2] = s * sol.d_rise
        gradient[heavy] = g - Dh / chord[heavy][:, None]
    return Sag(
        terms=terms, gradient=gradient, d_tension=d_tau, d_stiffness=d_ea, unstretched=L0, converged=converged
    )


def _where(bad: np.ndarray, shape) -> str:
    """'cable i' or 'configuration k, cable i' (1-based) of the first True of ``bad``."""
    index = np.unravel_index(int(np.argmax(bad.ravel())), shape)
    if len(index) == 1:
        return f"cable {index[0] + 1}"
    return f"configuration {index[-2] + 1}, cable {index[-1] + 1}"
