import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factorgraph_cal.files.io import load_robot
from factorgraph_cal.model.robot import Robot, Uncertainty

ROOT = Path(__file__).resolve().parents[1]
REELAX8 = ROOT / "data" / "reelax8.toml"
UNCERTAINTY = Uncertainty(
    anchor=0.02, attachment=1e-4, offset=0.1, cable_length=5e-4, tracker_position=5e-4, tracker_rotation=1e-3
)


def ring_robot(m: int, mass: float | None = 5.0) -> Robot:
    """m cables from two rings of anchors (upper and lower), crossed onto a small platform."""
    upper = (m + 1) // 2
    anchors, attachments = [], []
    for i in range(m):
        top = i < upper
        k = i if top else i - upper
        n = upper if top else m - upper
        phi = 2 * np.pi * (k + (0 if top else 0.5)) / n
        anchors.append([2.0 * np.cos(phi), 1.8 * np.sin(phi), 3.0 if top else 0.1])
        psi = phi + (0.6 if top else -0.8)
        attachments.append([0.2 * np.cos(psi), 0.2 * np.sin(psi), -0.1 if top else 0.1])
    return Robot(
        f"ring{m}",
        np.array(anchors),
        np.array(attachments),
        np.linspace(0.5, 0.8, m),
        UNCERTAINTY,
        platform_mass=mass,
        tension_min=1.0,
        tension_max=2000.0,
    )


@pytest.fixture(scope="session")
def reelax8() -> Robot:
    return load_robot(REELAX8)


def random_pose(rng, home, dx=0.3, deg=10.0):
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(0, deg))).as_matrix()
    return home + rng.uniform(-dx, dx, 3), R


def run_cli(*args, cwd=None):
    """Run the console entry point in a subprocess, as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "factorgraph_cal.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
    )
