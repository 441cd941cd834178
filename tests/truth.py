"""Estimates against simulated ground truth, as the tests check them: the share of the estimated
parameters whose truth lies inside 3σ, and the joint NEES per dimension with the full covariance
(the figure that shows an unmodelled effect first: issue 11)."""
from __future__ import annotations

import numpy as np

from factorgraph_cal.certify import estimate_error
from factorgraph_cal.covariance import Covariance
from factorgraph_cal.graph import ParameterLayout


def coverage(result, truth, groups=None, data_only: bool = False) -> tuple[float, float]:
    """(share inside 3σ, joint NEES / dimension) of ``result``'s estimate against the Robot ``truth``.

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
    return float(np.mean(np.abs(error[idx]) <= 3 * cov.sigmas[idx])), nees / dim


def assert_covers(coverages) -> None:
    """Issue 11's criterion over seeds of ``coverage`` pairs: on average ≥ 95 % of the parameters
    inside 3σ and a joint NEES ≤ 1.5 per dimension."""
    inside, joint = np.array(coverages).T
    assert inside.mean() >= 0.95 and joint.mean() <= 1.5, coverages


def assert_does_not_cover(coverages) -> None:
    """The same data with a simpler model fail that criterion (so the test can fail)."""
    inside, joint = np.array(coverages).T
    assert inside.mean() < 0.95 or joint.mean() > 1.5, coverages
