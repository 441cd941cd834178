"""A suspended robot (anchors on top only, CoGiRo-like): FK finds the physical branch below the
anchors, says when a residual is inconsistent with σ_cable_length, and validation reads right."""

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import save_poses
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.model.kinematics import consistency_bound, forward_kinematics, physical_position
from factorgraph_cal.model.robot import Robot, Uncertainty, Workspace, is_wrench_feasible, unwound_lengths

UNCERTAINTY = Uncertainty(
    anchor=0.01,
    attachment=1e-4,
    offset=0.05,
    cable_length=1e-4,
    tracker_position=5e-5,
    tracker_rotation=1.5e-4,
)
HOME = np.array([0.0, 0.0, 2.0])
TOP = 5.4


def cogiro(**fields) -> Robot:
    """8 cables from 4 posts of a 15 m × 11 m frame, all anchors at 5.4 m, crossed onto a 1 m cube."""
    anchors, attachments = [], []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        anchors.append([sx * 7.5 + 0.4 * sy, sy * 5.5, TOP])
        attachments.append([-sx * 0.5, sy * 0.5, 0.5])
        anchors.append([sx * 7.5, sy * 5.5 + 0.4 * sx, TOP])
        attachments.append([sx * 0.5, -sy * 0.5, -0.5])
    return Robot(
        "CoGiRo-like",
        np.array(anchors),
        np.array(attachments),
        np.full(8, 0.5),
        UNCERTAINTY,
        platform_mass=100.0,
        tension_min=5.0,
        tension_max=5000.0,
        **fields,
    )


@pytest.fixture(scope="module")
def poses():
    robot, rng = cogiro(), np.random.default_rng(0)
    P, R = [], []
    while len(P) < 40:
        p = HOME + rng.uniform([-4, -3, -1], [4, 3, 1.5])
        rot = Rotation.from_rotvec(rng.normal(0, 0.03, 3)).as_matrix()
        if is_wrench_feasible(robot, p, rot):
            P.append(p)
            R.append(rot)
    return np.array(P), np.array(R)


@pytest.mark.parametrize(
    "fields",
    [{}, {"home": HOME}, {"workspace": Workspace(np.array([-5, -4, 0.5]), np.array([5, 4, 4.0]))}],
    ids=["anchors' centre", "home", "workspace"],
)
def test_fk_on_exact_data_finds_the_truth(poses, fields):
    robot = cogiro(**fields)
    P, R = poses
    fk = forward_kinematics(robot, unwound_lengths(robot, P, R))
    assert np.abs(fk.positions - P).max() < 1e-9 and np.abs(fk.rotations - R).max() < 1e-9
    assert fk.converged.all() and fk.consistent.all() and fk.physical.all()


def test_fk_leaves_the_mirror_branch(poses):
    """Started at the mirror image above the anchors, the first solutions are not physical (LM stays
    above the anchors), so FK restarts from starts below them and returns the truth."""
    robot = cogiro(home=HOME)
    P, R = poses
    mirror = P.copy()
    mirror[:, 2] = 2 * TOP - P[:, 2]
    fk = forward_kinematics(
        robot, unwound_lengths(robot, P, R), initial=(mirror, np.tile(np.eye(3), (len(P), 1, 1)))
    )
    assert fk.restarted.all()
    assert np.abs(fk.positions - P).max() < 1e-9 and fk.physical.all() and fk.consistent.all()
    assert all(is_wrench_feasible(robot, p, r) for p, r in zip(fk.positions, fk.rotations))
    assert not physical_position(robot, mirror).any()


def test_fk_counts_inconsistent_residuals_apart(poses, tmp_path):
    robot = cogiro(home=HOME)
    P, R = poses
    rng = np.random.default_rng(1)
    rho = unwound_lengths(robot, P, R) + rng.normal(0, robot.uncertainty.cable_length, (len(P), robot.m))
    rho[:5, 3] += 0.005  # 50 σ on one cable of five configurations
    fk = forward_kinematics(robot, rho)
    assert fk.converged.all()
    assert fk.inconsistent[:5].all() and fk.consistent[5:].all()
    chi2 = (fk.residual_rms**2 * robot.m) / robot.uncertainty.cable_length**2
    assert (chi2[:5] > consistency_bound(robot.m)).all()
    worst = fk.residual_rms[:5].max() * 1e3
    assert (
        fk.summary()
        == f"converged {len(P)}/{len(P)}: {len(P) - 5} to a consistent residual, 5 to an inconsistent one of"
        f" up to {worst:.3f} mm RMS"
    )
    save_poses(
        tmp_path / "poses.csv",
        [f"c{k}" for k in range(len(P))],
        fk.positions,
        fk.rotations,
        fk.residual_rms,
        fk.consistent,
    )
    table = pd.read_csv(tmp_path / "poses.csv")
    assert table["consistent"].tolist() == [False] * 5 + [True] * (len(P) - 5)


POSITIONING_BOUND = 0.1  # % of the displacement: the calibrated robot's worst, which the nominal one fails


def test_odr_validation_on_a_suspended_robot():
    """Seeds 0–2: the calibrated robot positions every validation configuration within
    POSITIONING_BOUND, where the nominal robot fails that bound on each seed (so the test can fail)."""
    truth = cogiro(home=HOME)
    for seed in range(3):
        data = simulate(
            truth, configs=50, validation=10, outliers=0, seed=seed, workspace=(3, 2, 1), rotation_deg=5
        )
        result = calibrate(
            data.nominal_robot.with_parameters(attachments=truth.attachments), data.measurements
        )
        v = result.validation
        assert (
            v.displacement_final.positioning.max()
            < POSITIONING_BOUND
            < v.displacement_initial.positioning.max()
        ), seed
        assert not result.warnings
