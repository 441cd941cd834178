"""Priors: the laser tracker's pose measurement, nominal parameters (χ², §3.1.3), and the gauge."""

from __future__ import annotations

from functools import lru_cache

import gtsam
import numpy as np

from .cable import offset_value

HELD_SIGMA = 1e-6  # m: a held gauge component
FREE_SIGMA = 1e6  # m: a component the gauge leaves free


@lru_cache(maxsize=64)
def _tracker_noise(sigma_position: float, sigma_rotation: float):
    """The tracker's pose noise, in GTSAM's tangent order [ω, v]; one shared model per σ pair."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rotation] * 3 + [sigma_position] * 3))


def tracker_pose_prior(
    pose_key, position, rotation, sigma_position: float, sigma_rotation: float
) -> gtsam.PriorFactorPose3:
    """The tracker's pose of the platform, with its σ in GTSAM's tangent order [ω, v] (ODR, §3.1.2)."""
    pose = gtsam.Pose3(gtsam.Rot3(np.asarray(rotation, float)), np.asarray(position, float))
    return gtsam.PriorFactorPose3(
        pose_key, pose, _tracker_noise(float(sigma_position), float(sigma_rotation))
    )


def tracker_pose_priors(
    pose_keys, positions, rotations, sigma_position: float, sigma_rotation: float, poses=None
) -> list:
    """tracker_pose_prior of many configurations (one shared noise model); ``poses``: the same
    positions and rotations as gtsam.Pose3 already made (the factor copies its pose)."""
    noise = _tracker_noise(float(sigma_position), float(sigma_rotation))
    Pose3, Rot3, prior = gtsam.Pose3, gtsam.Rot3, gtsam.PriorFactorPose3
    if poses is not None:
        from itertools import repeat

        return list(map(prior, pose_keys, poses, repeat(noise)))
    return [
        prior(k, Pose3(Rot3(R), P), noise)
        for k, P, R in zip(pose_keys, np.asarray(positions, float), np.asarray(rotations, float))
    ]


def point_prior(key, nominal, sigma: float) -> gtsam.PriorFactorPoint3:
    """A nominal anchor or attachment with its σ per coordinate (χ², §3.1.3)."""
    return gtsam.PriorFactorPoint3(
        key, np.asarray(nominal, float), gtsam.noiseModel.Isotropic.Sigma(3, sigma)
    )


def offset_prior(key, nominal_offset: float, sigma: float) -> gtsam.PriorFactorDouble:
    """A nominal offset Δl with its σ (χ², §3.1.3)."""
    return gtsam.PriorFactorDouble(
        key, offset_value(nominal_offset), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    )


def gauge_factor(key, nominal, held) -> gtsam.PriorFactorPoint3:
    """Hold the chosen components (``held``: 3 booleans x, y, z) of a point at their nominal values.

    A diagonal prior, tight on held components and vanishing on free ones: unlike
    noiseModel.Constrained it leaves Marginals' covariances of the free components intact.
    """
    sigmas = np.where(np.asarray(held, bool), HELD_SIGMA, FREE_SIGMA)
    return gtsam.PriorFactorPoint3(key, np.asarray(nominal, float), gtsam.noiseModel.Diagonal.Sigmas(sigmas))
