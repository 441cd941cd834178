"""Validation on held-out configurations (§4.4.4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.kinematics import FKResult, forward_kinematics
from ..model.measurements import Measurements
from ..model.robot import Robot, calibration_residuals
from ..model.rotations import align_vectors, matrix_to_rotvec


@dataclass(frozen=True)
class DisplacementErrors:
    """Relative errors of FK displacements between every pair of validation configurations, %."""

    positioning: np.ndarray
    """100·|ΔP_λ − ΔP_meas| / |ΔP_meas| per pair."""
    orienting: np.ndarray
    """100·|Δr_λ − Δr_meas| / |Δr_meas| per pair, Δr the rotation vector of the relative rotation."""
    pairs: list[tuple[str, str]]
    """The configuration ids of each pair."""


def equation_residuals(
    robot: Robot, meas: Measurements, use_tracker: bool, fk: FKResult | None = None
) -> np.ndarray:
    """|f_{k,i}| per configuration and cable: at the tracker poses, or at the FK_LS pose (self-calibration).
    ``fk``: FK_LS of ``meas`` with ``robot`` when already solved."""
    if use_tracker and meas.has_tracker.all():
        return np.abs(
            calibration_residuals(
                robot, meas.tracker_positions, meas.tracker_rotations, meas.rho, meas.tensions
            )
        )
    fk = forward_kinematics(robot, meas.rho, tensions=meas.tensions) if fk is None else fk
    return np.abs(calibration_residuals(robot, fk.positions, fk.rotations, meas.rho, meas.tensions))


def register_frame(model_positions: np.ndarray, tracker_positions: np.ndarray) -> np.ndarray:
    """Rotation from a self-calibrated base frame to the tracker's (Kabsch on centred positions).

    Self-calibration fixes its frame by holding nominal components (§4.4.1), so its frame is a rigid
    motion away from the tracker's; displacements differ from the tracker's by that rotation.
    """
    a = model_positions - model_positions.mean(axis=0)
    b = tracker_positions - tracker_positions.mean(axis=0)
    return align_vectors(b, a)


def displacement_errors(
    robot: Robot, meas: Measurements, frame: np.ndarray | None = None, fk: FKResult | None = None
) -> DisplacementErrors | None:
    """§4.4.4's positioning and orienting errors with the parameters of ``robot``; None without
    at least two validation configurations carrying tracker poses. ``frame``: rotation from the
    robot's base frame to the tracker's (register_frame), identity by default. ``fk``: FK_LS of
    every configuration of ``meas`` with ``robot`` when already solved."""
    has = meas.has_tracker
    meas = meas.subset(has)
    if len(meas) < 2:
        return None
    fk = forward_kinematics(robot, meas.rho, tensions=meas.tensions) if fk is None else _rows(fk, has)
    j, k = np.triu_indices(len(meas), 1)
    dP_meas = meas.tracker_positions[k] - meas.tracker_positions[j]
    dP_fk = (fk.positions[k] - fk.positions[j]) @ (np.eye(3) if frame is None else frame).T

    def relative_rotvec(R):
        return matrix_to_rotvec(np.swapaxes(R[j], 1, 2) @ R[k])

    dr_meas, dr_fk = relative_rotvec(meas.tracker_rotations), relative_rotvec(fk.rotations)
    pos = 100 * np.linalg.norm(dP_fk - dP_meas, axis=1) / np.linalg.norm(dP_meas, axis=1)
    ori = 100 * np.linalg.norm(dr_fk - dr_meas, axis=1) / np.linalg.norm(dr_meas, axis=1)
    return DisplacementErrors(pos, ori, [(meas.ids[a], meas.ids[b]) for a, b in zip(j, k)])


def _rows(fk: FKResult, mask) -> FKResult:
    """The FK results of the configurations selected by ``mask``."""
    return FKResult(
        fk.positions[mask], fk.rotations[mask], fk.residual_rms[mask], fk.iterations[mask], fk.converged[mask]
    )
