"""The χ² distribution's tail and its quantiles, in the standard library's math.

What the tool needs of scipy.stats.chi2 (sf, logsf, isf): the kernel thresholds, FK's consistency
bound and the χ² test of a fit. Importing scipy.stats costs a fresh `factorgraph-cal calibrate` 0.3 s
(any scipy subpackage at least 0.15 s), more than calibrating the bundled data (issue 13 §1), so the
regularised upper incomplete gamma function Q(a, x) is computed here: its power series below
x = a + 1 and Lentz's continued fraction above (Numerical Recipes §6.2, the method of Cephes' igamc,
which scipy uses), both in log space so that far tails do not underflow.
tests/test_rotations.py checks them against scipy.stats.chi2 to 1e-12 (relative).
"""
from __future__ import annotations

import math

_EPS = 1e-16
_TINY = 1e-300


def _log_q(a: float, x: float) -> float:
    """log Q(a, x) = log Γ(a, x)/Γ(a), for a > 0, x ≥ 0."""
    if x <= 0:
        return 0.0
    log_front = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1:  # series for P(a, x) = 1 − Q
        term = total = 1.0 / a
        n = a
        while abs(term) > abs(total) * _EPS:
            n += 1
            term *= x / n
            total += term
        p = math.exp(log_front + math.log(total))
        return math.log1p(-p) if p < 1 else -math.inf
    b = x + 1 - a  # continued fraction for Q (modified Lentz)
    c, d = 1 / _TINY, 1 / b
    h = d
    i = 0
    while True:
        i += 1
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < _EPS or i > 10_000:
            break
    return log_front + math.log(h)


def logsf(x: float, dof: float) -> float:
    """log P(χ²_dof > x)."""
    return _log_q(dof / 2, x / 2)


def sf(x: float, dof: float) -> float:
    """P(χ²_dof > x), the upper tail."""
    return math.exp(logsf(x, dof))


def isf(tail: float, dof: float) -> float:
    """The x with P(χ²_dof > x) = tail (0 < tail < 1): Newton's method on log Q, kept inside a bracket
    that bisection narrows when a step leaves it."""
    target = math.log(tail)
    lo, hi = 0.0, max(2.0 * dof, 1.0)
    while logsf(hi, dof) > target:
        lo, hi = hi, 2 * hi
    x = 0.5 * (lo + hi)
    for _ in range(200):
        f = logsf(x, dof) - target
        if f > 0:
            lo = x
        else:
            hi = x
        # d/dx log Q = −pdf/Q, pdf the χ² density
        log_pdf = (dof / 2 - 1) * math.log(x) - x / 2 - (dof / 2) * math.log(2) - math.lgamma(dof / 2)
        slope = -math.exp(log_pdf - (f + target))
        step = x - f / slope if slope < 0 else math.nan
        x_new = step if lo < step < hi else 0.5 * (lo + hi)
        if abs(x_new - x) <= 1e-15 * x:
            return x_new
        x = x_new
    return x
