"""The tracker-target factors: residuals against their definitions and Jacobians against central
differences through Values.retract."""

import gtsam
import numpy as np
import pytest

from factors.target import (
    estimated_targets_factor,
    frame_point_prior,
    reference_point_factor,
    target_point_factor,
)

X, W, A = gtsam.symbol("x", 1), gtsam.symbol("w", 0), gtsam.symbol("a", 1)
TARGETS = [gtsam.symbol("t", j) for j in (1, 2, 3)]
DIM = {"x": 6, "w": 6, "a": 3, "t": 3}


def dim(key):
    return DIM[chr(gtsam.Symbol(key).chr())]


def check_jacobians(factor, values, h=1e-6):
    analytic, _ = factor.linearize(values).jacobian()
    cols = []
    for key in factor.keys():
        for j in range(dim(key)):

            def moved(s):
                delta = gtsam.VectorValues()
                for k in factor.keys():
                    d = np.zeros(dim(k))
                    if k == key:
                        d[j] = s
                    delta.insert(k, d)
                return values.retract(delta)

            cols.append((factor.whitenedError(moved(h)) - factor.whitenedError(moved(-h))) / (2 * h))
    np.testing.assert_allclose(analytic, np.column_stack(cols), atol=1e-6 * max(1.0, np.abs(analytic).max()))


def pose(rng, z=1.5):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.4, 3)), rng.normal(0, 0.5, 3) + [0, 0, z])


@pytest.mark.parametrize("seed", range(3))
def test_known_target_is_the_point_distance(seed):
    rng = np.random.default_rng(seed)
    T, p = pose(rng), rng.normal(0, 0.2, 3)
    m = T.transformFrom(p) + rng.normal(0, 1e-3, 3)
    v = gtsam.Values()
    v.insert(X, T)
    f = target_point_factor(X, m, p, 5e-4)
    assert 2 * f.error(v) == pytest.approx(np.sum((T.transformFrom(p) - m) ** 2) / 5e-4**2, rel=1e-9)
    check_jacobians(f, v)


@pytest.mark.parametrize("seed", range(3))
def test_estimated_targets(seed):
    rng = np.random.default_rng(seed)
    T = pose(rng)
    v = gtsam.Values()
    v.insert(X, T)
    p = rng.normal(0, 0.2, (3, 3))
    for k, pj in zip(TARGETS, p):
        v.insert(k, pj)
    m = np.array([T.transformFrom(pj) for pj in p]) + rng.normal(0, 1e-3, (3, 3))
    f = estimated_targets_factor(X, TARGETS, m, 5e-4)
    np.testing.assert_allclose(
        f.unwhitenedError(v), (np.array([T.transformFrom(pj) for pj in p]) - m).ravel(), atol=1e-12
    )
    check_jacobians(f, v)
    check_jacobians(estimated_targets_factor(X, TARGETS[:1], m[:1], 5e-4), v)  # one target seen


@pytest.mark.parametrize("seed", range(3))
def test_frame_prior_and_reference(seed):
    rng = np.random.default_rng(seed)
    frame, a = pose(rng, z=0.0), rng.normal(0, 2, 3)
    v = gtsam.Values()
    v.insert(W, frame)
    v.insert(A, a)
    a0 = frame.transformFrom(a) + rng.normal(0, 1e-2, 3)
    f = frame_point_prior(W, A, a0, 0.01)
    np.testing.assert_allclose(f.unwhitenedError(v), frame.transformFrom(a) - a0, atol=1e-12)
    check_jacobians(f, v)
    r = rng.normal(0, 2, 3)
    g = reference_point_factor(W, r, frame.transformTo(r) + 1e-4, 5e-4)
    np.testing.assert_allclose(g.unwhitenedError(v), -1e-4 * np.ones(3), atol=1e-12)
    check_jacobians(g, v)
