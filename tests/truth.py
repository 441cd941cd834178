"""Estimates against simulated ground truth, as the tests check them: the share of the estimated
parameters whose truth lies inside 3σ, and the joint NEES with the full covariance (the figure that
shows an unmodelled effect first).

σ are checked two-sided on the NEES pooled over seeds: when the covariance is honest and the seeds
independent, the sum of the seeds' NEES is χ² with the sum of their dimensions, so it must lie
between that law's ALPHA/2 and 1 − ALPHA/2 quantiles. Too small a σ fails the upper bound, too
large a σ the lower one; each check also shows it has the power to reject the same estimates with
their covariance ×4 (INFLATED) or ÷4, so a pass is not for want of data."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from factorgraph_cal.graph.layout import ParameterLayout
from factorgraph_cal.report.certify import estimate_error
from factorgraph_cal.uncertainty.covariance import Covariance

ALPHA = 0.01
"""False-fail rate of one pooled check with honest σ (the seeds are fixed, so a given check passes
or fails deterministically; this is the chance that a correct model's seeds land in a tail)."""
INFLATED = 4.0
"""A covariance this many times too large (or too small) must fail the same check."""


class Coverage(tuple):
    """One seed's (share inside 3σ, NEES / dimension); it unpacks as that pair and keeps ``nees``
    and ``dim`` for pooling over seeds."""

    def __new__(cls, inside: float, nees: float, dim: int):
        self = super().__new__(cls, (float(inside), float(nees) / dim))
        self.inside, self.nees, self.dim = float(inside), float(nees), int(dim)
        return self

    def scaled(self, factor: float) -> Coverage:
        """The same estimate with its covariance multiplied by ``factor`` (NEES ÷ factor; the share
        inside 3σ is kept, the check below judges σ by the NEES)."""
        return Coverage(self.inside, self.nees / factor, self.dim)


def coverage(result, truth, groups=None, data_only: bool = False) -> Coverage:
    """Coverage (share inside 3σ, joint NEES / dimension; .nees, .dim) of ``result``'s estimate
    against the Robot ``truth``.

    The error is certify.estimate_error's (a self-calibration's truth moved rigidly onto the gauge it
    held); parameters held by the gauge (σ = 0) are left out. ``groups``: the ParameterLayout groups
    to judge (e.g. ("anchors", "offsets")), default every estimated parameter. ``data_only``: with
    the covariance of the data alone, without the consider term of held parameters (consider.py).
    """
    error = estimate_error(result, truth)
    cov = Covariance(result.names, result.covariance.data_matrix) if data_only else result.covariance
    idx = np.arange(len(result.names))
    if groups is not None:
        group_of = ParameterLayout.from_names(result.names).group_of
        idx = idx[[group_of[j] in groups for j in idx]]
    idx = idx[cov.sigmas[idx] > 0]
    nees, dim = cov.nees(error, idx)
    return Coverage(np.mean(np.abs(error[idx]) <= 3 * cov.sigmas[idx]), nees, dim)


def pooled(coverages) -> tuple[float, int, float, float]:
    """(Σ NEES, Σ dim, lower, upper bound) over seeds: the χ²(Σ dim) quantiles ALPHA/2, 1 − ALPHA/2."""
    nees = sum(c.nees for c in coverages)
    dof = sum(c.dim for c in coverages)
    return nees, dof, float(chi2.ppf(ALPHA / 2, dof)), float(chi2.ppf(1 - ALPHA / 2, dof))


def nees_consistent(coverages) -> bool:
    """The pooled NEES inside its two-sided χ² bounds."""
    nees, _, lo, hi = pooled(coverages)
    return lo <= nees <= hi


def describe(coverages) -> str:
    nees, dof, lo, hi = pooled(coverages)
    inside = np.mean([c.inside for c in coverages])
    return (
        f"pooled NEES {nees:.1f} for {dof} dof ({nees / dof:.3f} per dim), accepted in [{lo:.1f}, {hi:.1f}]"
        f" (α = {ALPHA}); {100 * inside:.1f} % inside 3σ; per seed"
        f" {[round(c.nees / c.dim, 3) for c in coverages]}"
    )


def inflated(coverages, factor: float = INFLATED) -> list[Coverage]:
    """The same estimates with their covariance ×``factor`` (factor < 1: understated)."""
    return [c.scaled(factor) for c in coverages]


def assert_covers(coverages) -> None:
    """Over seeds of ``coverage``: on average ≥ 95 % of the parameters inside 3σ and the pooled NEES
    inside its two-sided χ² bounds; the same estimates with their covariance ×INFLATED and
    ÷INFLATED are rejected by that check (it bites both ways at this many dof)."""
    inside = np.mean([c.inside for c in coverages])
    assert inside >= 0.95 and nees_consistent(coverages), describe(coverages)
    assert_inflated_fails(coverages)


def assert_inflated_fails(coverages, factor: float = INFLATED) -> None:
    """The pooled check rejects the estimates with their covariance ×``factor`` and ÷``factor``
    (else the seeds hold too few dof for it to judge σ: pool more seeds)."""
    for f in (factor, 1 / factor):
        assert not nees_consistent(inflated(coverages, f)), (
            f"covariance ×{f:g} not rejected: {describe(inflated(coverages, f))}"
        )


def assert_does_not_cover(coverages) -> None:
    """The same data with a simpler model fail that criterion (so the test can fail)."""
    inside = np.mean([c.inside for c in coverages])
    assert inside < 0.95 or not nees_consistent(coverages), describe(coverages)
