"""The configurations an incremental session has received: every one, in arrival order, and its
identification configurations stacked (the rows its graph is built from, indexed 0, 1, … as they
arrived). Validation configurations are kept, never used for identification."""

from __future__ import annotations

import numpy as np

from ..calibration.pipeline import ProblemError
from ..model.measurements import IDENTIFICATION, Measurements
from ..model.robot import Robot


def stack_measurements(parts: list[Measurements]) -> Measurements:
    """The configurations of ``parts`` one after another (tensions kept when every part has them;
    tracker target points kept when any part has them, NaN — not seen — in the parts without)."""
    targets = max((p.target_points.shape[1] for p in parts if p.target_points is not None), default=0)

    def points(p: Measurements) -> np.ndarray:
        out = np.full((len(p), targets, 3), np.nan)
        if p.target_points is not None:
            out[:, : p.target_points.shape[1]] = p.target_points
        return out

    return Measurements(
        ids=tuple(i for p in parts for i in p.ids),
        rho=np.vstack([p.rho for p in parts]),
        tracker_positions=np.vstack([p.tracker_positions for p in parts]),
        tracker_rotations=np.vstack([p.tracker_rotations for p in parts]),
        tensions=None if any(p.tensions is None for p in parts) else np.vstack([p.tensions for p in parts]),
        sets=np.concatenate([p.sets for p in parts]),
        target_points=np.vstack([points(p) for p in parts]) if targets else None,
    )


class SessionData:
    """What a session has received, one configuration at a time."""

    def __init__(self, robot: Robot, self_calibration: bool, warnings: list[str]):
        self.robot, self.self_calibration = robot, self_calibration
        self.warnings = warnings
        """The session's warnings (shared): the tensions taken for elastic cables are said there."""
        self.parts: list[Measurements] = []
        """One Measurements per configuration, in arrival order."""
        self.ids: set[str] = set()
        """Their configuration ids."""
        self.ident: Measurements | None = None
        """The identification configurations stacked in arrival order (None before the first)."""
        self.distributed: set[str] = set()
        """The ids whose tensions the tension distribution gave (no
        tau columns): their σ carry its model error."""

    @property
    def measurements(self) -> Measurements | None:
        """Every configuration received, in order."""
        return stack_measurements(self.parts) if self.parts else None

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def checked(self, meas: Measurements) -> Measurements:
        """``meas`` ready to append: ProblemError for an id received already or given twice; for
        elastic cables without tau columns, the tensions of the tension distribution, as batch
        calibration takes them (solve.cable_tensions, said once in ``warnings``), so that every
        configuration of the session has tensions and the elastic model holds for all of them."""
        dup = [c for c in meas.ids if c in self.ids]
        if dup or len(set(meas.ids)) != len(meas.ids):
            raise ProblemError(
                f"duplicate configuration id {(dup or [c for c in meas.ids if meas.ids.count(c) > 1])[0]!r}"
            )
        if not self.robot.elastic or meas.tensions is not None:
            return meas
        from ..calibration.solve import cable_tensions

        said: list[str] = []
        out = cable_tensions(self.robot, meas, self.self_calibration, said)
        if out is not meas:
            self.distributed.update(meas.ids)
        self.warnings.extend(w for w in said if w not in self.warnings)
        return out

    def append(self, row: Measurements) -> Measurements:
        """Keep one configuration (checked); returns it."""
        self.parts.append(row)
        self.ids.add(row.ids[0])
        if row.sets[0] == IDENTIFICATION:
            self.ident = row if self.ident is None else stack_measurements([self.ident, row])
        return row
