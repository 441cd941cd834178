"""The level start: where self-calibration restarts when its first solution is a local minimum (issue 11 §5).

Self-calibration starts its poses at FK_LS with the nominal parameters (§4.4.3). On a small robot
whose offsets are uncertain to a sizeable fraction of a cable length (a 1 m frame, σ_Δl = 10 cm),
FK_LS absorbs the length errors in the rotation, which a 16 cm platform barely constrains: the
start poses are 30–160° off a platform that was never rotated by more than 6.5°, and the solve from
there stops in a local minimum (χ² in the thousands for 68 degrees of freedom).

The level start solves the self-calibration with the parameters held by their χ² priors and every
platform held level by a prior on its rotation (identity in the base frame, the orientation FK_LS
itself starts from, LEVEL_ROTATION_SIGMA): the lengths' errors go into the offsets and anchors,
where the priors allow them, instead of into the rotations. Its solution is only a start: the
screening and the least-squares solve run from it without the rotation priors, so the answer is
the data's own least-squares solution, and the platform rotates as far as the data say.

Measured (benchmarks/bench_global_minimum.py, figures in benchmarks/RESULTS.md): on an IRMA8-like
1 m robot without gross errors, WLS and χ² self-calibration reach the global minimum on 10 of 10
seeds with the restart (20° rotations: still 10 of 10). Also tried, from FK_LS: a homotopy in the
priors' σ (parameters released in five steps) reached 3 of 10, so the FK_LS rotations are the trap,
not the parameters; a graduated noise scale (robust kernels on σ from the residuals' MAD, the
rotation prior released or kept) did no better than the Huber level start with gross errors.
With 4 gross errors the restarts reach it on 9 (WLS) and 6 (χ²) of 10 seeds.
Only a solution that fails the χ² test is restarted: the default path is unchanged otherwise.
"""
from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np

from .graph import Problem, build_graph, pose_key
from .pipeline import Fit, fit, levenberg_marquardt

LEVEL_ROTATION_SIGMA = 0.01
"""σ of the rotation prior that holds each platform level in the level start (rad, ≈ 0.6°)."""
FREE = 1e3
"""σ of the same prior's translation components (m): no constraint."""
LEVEL_KERNELS = ("huber", "cauchy")
"""The level start's kernels on the cable factors, tried in turn while the fit from it fails the χ²
test. With 4 gross errors among 34 configurations of the IRMA8-like robot, the fit from a least-squares
level start reached the global minimum on 1–3 of 10 seeds, from Huber on 6 (WLS) and 6 (χ²), from
Cauchy on 8 and 4, from Geman–McClure on 1 and 3."""


def level_start(problem: Problem, start: gtsam.Values, max_iterations: int, stages: list, kernel: str = "huber") -> gtsam.Values:
    """The self-calibration of ``problem`` with χ² priors on the parameters (no gauge), every pose's
    rotation held at identity with σ LEVEL_ROTATION_SIGMA and the cable factors in ``kernel``,
    solved by LM from the parameters and positions of ``start`` with level rotations. Returns its
    solution (a start for pipeline.fit)."""
    levelled = replace(problem, method="chi2", gauge=None, attachment_gauge=None)
    values = gtsam.Values(start)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([LEVEL_ROTATION_SIGMA] * 3 + [FREE] * 3))
    cg = build_graph(levelled, values, kernel)
    for k in range(len(problem.measurements)):
        level = gtsam.Pose3(gtsam.Rot3(), values.atPose3(pose_key(k)).translation())
        values.update(pose_key(k), level)
        cg.graph.add(gtsam.PriorFactorPose3(pose_key(k), level, noise))
    out, stage = levenberg_marquardt(cg.graph, values, max_iterations, f"level start ({kernel}, χ² priors, platform held level)")
    stages.append(stage)
    return out


def fit_self_calibration(problem: Problem, start: gtsam.Values, robust: str, scheme: str, max_iterations: int,
                         stages: list, warnings: list, graph=None) -> Fit:
    """pipeline.fit from ``start``; for a self-calibration by complete identification whose solution
    fails the χ² test, fit again from the level start with each of LEVEL_KERNELS in turn, and keep
    the first such fit that passes the test. Otherwise the first fit is kept, as before the restart
    existed (a restarted fit that fails too may have flagged many configurations as outliers; on one
    IRMA8-like seed so many that the rest was not identifiable). A local minimum that remains is
    kept and reported by the χ² warning, as before. Every fit's stages are in ``stages``, in the
    order run (the restarts' start with 'level start (kernel, …)'); the returned Fit's
    ``stage`` is the final solve of the fit kept. Algorithm 1 (``scheme`` 'alternating') is not
    restarted: it is the paper's slow reference scheme, run as asked."""
    first_warnings: list = []
    first = fit(problem, start, robust, scheme, max_iterations, stages, first_warnings, graph)
    if not problem.self_calibration or scheme != "complete" or first.consistent:
        warnings += first_warnings
        return first
    for kernel in LEVEL_KERNELS:
        retry_warnings: list = []
        restarted = level_start(problem, start, max_iterations, stages, kernel)
        second = fit(problem, restarted, robust, scheme, max_iterations, stages, retry_warnings, graph)
        if second.consistent:
            warnings += retry_warnings
            return second
    warnings += first_warnings
    return first

