"""File formats: robot TOML, measurements CSV, poses CSV, truth TOML. The only reader of user files.

Every problem in a file raises InputError naming the file, the place (row and column, or TOML
table and key with its line) and the reason; the CLI prints it as one line and exits with code 2.
"""
from __future__ import annotations

import math
import os
import re
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w
from scipy.spatial.transform import Rotation

from .measurements import IDENTIFICATION, SETS, Measurements
from .robot import Robot, Uncertainty

QUATERNION_TOLERANCE = 1e-3
POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
ROBOT_KEYS = {"name", "platform_mass", "tension_min", "tension_max", "cables", "uncertainty"}


class InputError(ValueError):
    """A bad input file: where and why."""

    def __init__(self, path, where: str, reason: str):
        self.path, self.where, self.reason = str(path), where, reason
        super().__init__(f"{self.path}: {where}: {reason}" if where else f"{self.path}: {reason}")


def atomic_write(path, data: str | bytes) -> Path:
    """Write a file under a temporary name in the same folder, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# ---------------------------------------------------------------- robot TOML

def _toml_line(text: str, cable: int | None, key: str) -> int | None:
    """Line (1-based) of ``key`` inside the cable-th [[cables]] table, or inside [key] / at top level."""
    lines = text.splitlines()
    if cable is None:
        for n, line in enumerate(lines, 1):
            if re.match(rf"\s*(\[{re.escape(key)}\]|{re.escape(key)}\s*=)", line):
                return n
        return None
    seen = 0
    for n, line in enumerate(lines, 1):
        if re.match(r"\s*\[\[cables\]\]", line):
            seen += 1
        elif seen == cable and re.match(rf"\s*{re.escape(key)}\s*=", line):
            return n
        elif seen > cable:
            break
    return None


def _number(value, path, where, *, positive=False, nonnegative=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, where, f"{value!r} is not a number")
    if not math.isfinite(value):
        raise InputError(path, where, f"{value!r} is not finite")
    if positive and value <= 0:
        raise InputError(path, where, f"{value!r} must be positive")
    if nonnegative and value < 0:
        raise InputError(path, where, f"{value!r} must not be negative")
    return float(value)


def _vector3(value, path, where) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3:
        raise InputError(path, where, f"{value!r} is not a list of 3 numbers")
    return np.array([_number(v, path, where) for v in value])


def robot_from_toml(text: str, path="robot.toml") -> Robot:
    """Parse and validate a robot file's text (format in the README)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, "", f"not valid TOML: {exc}") from None

    def where(cable, key):
        line = _toml_line(text, cable, key)
        place = f"cable {cable}, {key}" if cable else key
        return f"line {line}, {place}" if line else place

    cables = doc.get("cables")
    if not isinstance(cables, list) or not all(isinstance(c, dict) for c in cables):
        raise InputError(path, "cables", "no [[cables]] tables")
    if len(cables) < 6:
        raise InputError(path, "cables", f"fewer than 6 cables ({len(cables)}): a 6-DOF platform needs at least 6")
    anchors, attachments, offsets = [], [], []
    for k, cable in enumerate(cables, 1):
        for key in ("anchor", "attachment", "offset"):
            if key not in cable:
                raise InputError(path, where(k, key), f"cable {k} has no '{key}'")
        anchors.append(_vector3(cable["anchor"], path, where(k, "anchor")))
        attachments.append(_vector3(cable["attachment"], path, where(k, "attachment")))
        offsets.append(_number(cable["offset"], path, where(k, "offset")))
    anchors = np.array(anchors)
    for i in range(len(anchors)):
        for j in range(i + 1, len(anchors)):
            if np.linalg.norm(anchors[i] - anchors[j]) < 1e-6:
                raise InputError(path, where(j + 1, "anchor"), f"cables {i + 1} and {j + 1} have the same anchor")

    unc = doc.get("uncertainty")
    if not isinstance(unc, dict):
        raise InputError(path, "uncertainty", "missing [uncertainty] table")
    values = {}
    for key in Uncertainty.FIELDS:
        if key not in unc:
            raise InputError(path, where(None, "uncertainty"), f"[uncertainty] has no '{key}'")
        values[key] = _number(unc[key], path, f"uncertainty.{key}", positive=True)

    name = doc.get("name", Path(str(path)).stem)
    if not isinstance(name, str):
        raise InputError(path, where(None, "name"), f"{name!r} is not text")
    mass = doc.get("platform_mass")
    if mass is not None:
        mass = _number(mass, path, where(None, "platform_mass"), nonnegative=True)
    t_min = _number(doc.get("tension_min", 10.0), path, where(None, "tension_min"), nonnegative=True)
    t_max = _number(doc.get("tension_max", 1000.0), path, where(None, "tension_max"), positive=True)
    if t_max <= t_min:
        raise InputError(path, where(None, "tension_max"), f"tension_max {t_max:g} must exceed tension_min {t_min:g}")
    return Robot(
        name=name,
        anchors=anchors,
        attachments=np.array(attachments),
        offsets=np.array(offsets),
        uncertainty=Uncertainty(**values),
        platform_mass=mass,
        tension_min=t_min,
        tension_max=t_max,
        extra={k: v for k, v in doc.items() if k not in ROBOT_KEYS},
    )


def load_robot(path) -> Robot:
    """Read and validate a robot TOML file."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror}") from None
    return robot_from_toml(text, path)


def robot_to_dict(robot: Robot) -> dict:
    """The robot file's structure (README format) as plain Python values."""
    doc = {"name": robot.name}
    if robot.platform_mass is not None:
        doc["platform_mass"] = float(robot.platform_mass)
    doc["tension_min"] = float(robot.tension_min)
    doc["tension_max"] = float(robot.tension_max)
    doc["cables"] = [
        {"anchor": [float(v) for v in a], "attachment": [float(v) for v in b], "offset": float(dl)}
        for a, b, dl in zip(robot.anchors, robot.attachments, robot.offsets)
    ]
    doc["uncertainty"] = {k: float(getattr(robot.uncertainty, k)) for k in Uncertainty.FIELDS}
    return doc


def save_robot(robot: Robot, path, extra: dict | None = None) -> Path:
    """Write a robot file that load_robot reads back; ``extra`` adds top-level tables or keys."""
    doc = robot_to_dict(robot)
    if extra:
        doc = {**{k: v for k, v in doc.items() if k not in ("cables", "uncertainty")}, **extra,
               "cables": doc["cables"], "uncertainty": doc["uncertainty"]}
    return atomic_write(path, tomli_w.dumps(doc))


# ---------------------------------------------------------------- measurements CSV

def _cell_error(path, row: int, column: str, reason: str, lines: bool = True) -> InputError:
    return InputError(path, f"row {row} (line {row + 1}), column {column}" if lines else f"row {row}, column {column}", reason)


def _numeric_column(frame: pd.DataFrame, column: str, path, *, nonnegative=False, allow_empty=False, lines=True) -> np.ndarray:
    out = np.full(len(frame), np.nan)
    for i, text in enumerate(frame[column]):
        text = text.strip()
        if text == "":
            if allow_empty:
                continue
            raise _cell_error(path, i + 1, column, "empty value", lines)
        try:
            value = float(text)
        except ValueError:
            raise _cell_error(path, i + 1, column, f"{text!r} is not a number", lines) from None
        if not math.isfinite(value):
            raise _cell_error(path, i + 1, column, f"{text!r} is not finite", lines)
        if nonnegative and value < 0:
            raise _cell_error(path, i + 1, column, f"negative value {value:g}", lines)
        out[i] = value
    return out


def _indexed_columns(frame: pd.DataFrame, prefix: str) -> list[int]:
    return sorted(int(c[len(prefix):]) for c in frame.columns if re.fullmatch(rf"{prefix}\d+", c))


def _cable_columns(frame, prefix, m, path, what):
    padded = [c for c in frame.columns if re.fullmatch(rf"{prefix}0\d*", str(c))]
    if padded:
        raise InputError(path, f"column {padded[0]}", f"cable columns are numbered from 1 without leading zeros ({prefix}1 … {prefix}{m})")
    found = _indexed_columns(frame, prefix)
    for i in range(1, m + 1):
        if i not in found:
            raise InputError(path, f"column {prefix}{i}", f"missing {what} column: the robot has {m} cables")
    extra = [i for i in found if i > m or i < 1]
    if extra:
        raise InputError(path, f"column {prefix}{extra[0]}", f"extra cable column: the robot has {m} cables")
    return [f"{prefix}{i}" for i in range(1, m + 1)]


def measurements_from_frame(frame: pd.DataFrame, m: int, path="measurements.csv", lines: bool = True) -> Measurements:
    """Validate a table of text cells (README format) against a robot with m cables.
    ``lines``: name the file line of a row too (a CSV file, whose header is line 1)."""
    frame = frame.rename(columns=lambda c: str(c).strip())
    if "config" not in frame.columns:
        raise InputError(path, "column config", "missing: every row needs a configuration id")
    if len(frame) == 0:
        raise InputError(path, "", "no configurations")
    ids, first_row = [], {}
    for i, text in enumerate(frame["config"], 1):
        text = text.strip()
        if not text:
            raise _cell_error(path, i, "config", "empty configuration id", lines)
        if text in first_row:
            raise _cell_error(path, i, "config", f"duplicate configuration id {text!r} (first at row {first_row[text]})", lines)
        first_row[text] = i
        ids.append(text)

    rho = np.column_stack([_numeric_column(frame, c, path, nonnegative=True, lines=lines) for c in _cable_columns(frame, "rho_", m, path, "cable length")])

    n = len(frame)
    positions, rotations = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    present = [c for c in POSE_COLUMNS if c in frame.columns]
    if present:
        for c in POSE_COLUMNS:
            if c not in frame.columns:
                raise InputError(path, f"column {c}", f"missing: a tracker pose needs all of {','.join(POSE_COLUMNS)}")
        pose = np.column_stack([_numeric_column(frame, c, path, allow_empty=True, lines=lines) for c in POSE_COLUMNS])
        for i in range(n):
            empty = np.isnan(pose[i])
            if empty.all():
                continue
            if empty.any():
                col = POSE_COLUMNS[int(np.flatnonzero(empty)[0])]
                raise _cell_error(path, i + 1, col, "incomplete tracker pose: give all 7 values or none", lines)
            q = pose[i, 3:]
            norm = np.linalg.norm(q)
            if abs(norm - 1) > QUATERNION_TOLERANCE:
                raise _cell_error(path, i + 1, "qw", f"quaternion norm {norm:.6f} is not 1 (tolerance {QUATERNION_TOLERANCE:g})", lines)
            positions[i] = pose[i, :3]
            rotations[i] = Rotation.from_quat(q / norm, scalar_first=True).as_matrix()

    tensions = None
    if _indexed_columns(frame, "tau_"):
        tensions = np.column_stack([_numeric_column(frame, c, path, nonnegative=True, lines=lines) for c in _cable_columns(frame, "tau_", m, path, "tension")])

    sets = np.full(n, IDENTIFICATION, dtype=object)
    if "set" in frame.columns:
        for i, text in enumerate(frame["set"], 1):
            text = text.strip()
            if text and text not in SETS:
                raise _cell_error(path, i, "set", f"{text!r} is not one of {', '.join(SETS)}", lines)
            sets[i - 1] = text or IDENTIFICATION
    return Measurements(tuple(ids), rho, positions, rotations, tensions, sets.astype(str))


PHYSICAL_SCALE = 10.0
"""A cable length or a tracker position beyond this many frame diagonals (of the anchors' bounding box) is impossible."""


def check_physical(meas: Measurements, robot: Robot, path="measurements.csv", lines: bool = True) -> None:
    """Refuse physically impossible values (InputError naming row and column): a cable length not
    positive or longer than PHYSICAL_SCALE frame diagonals, a tracker position farther than that from
    the frame (the anchors' bounding box). Negative tensions are refused by measurements_from_frame."""
    low, high = robot.anchors.min(axis=0), robot.anchors.max(axis=0)
    bound = PHYSICAL_SCALE * float(np.linalg.norm(high - low))
    for i, j in zip(*np.nonzero((meas.rho <= 0) | (meas.rho > bound))):
        rho = meas.rho[i, j]
        reason = (f"cable length {rho:g} m must be positive" if rho <= 0 else
                  f"cable length {rho:g} m is longer than {PHYSICAL_SCALE:g}× the frame's diagonal ({bound:.3g} m)")
        raise _cell_error(path, int(i) + 1, f"rho_{j + 1}", reason, lines)
    outside = np.linalg.norm(np.clip(meas.tracker_positions, low, high) - meas.tracker_positions, axis=1)
    for i in np.flatnonzero(np.nan_to_num(outside) > bound):
        column = POSE_COLUMNS[int(np.argmax(np.abs(np.clip(meas.tracker_positions[i], low, high) - meas.tracker_positions[i])))]
        raise _cell_error(path, int(i) + 1, column, f"tracker position {outside[i]:.3g} m from the frame, more than "
                          f"{PHYSICAL_SCALE:g}× its diagonal ({bound:.3g} m)", lines)


def load_measurements(path, m: int) -> Measurements:
    """Read and validate a measurements CSV for a robot with m cables."""
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except FileNotFoundError:
        raise InputError(path, "", "no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(path, "", f"not a readable CSV table: {str(exc).strip().splitlines()[0]}") from None
    return measurements_from_frame(frame, m, path)


def measurements_to_frame(meas: Measurements) -> pd.DataFrame:
    """The README's CSV layout for a Measurements."""
    m = meas.rho.shape[1]
    cols = {"config": list(meas.ids)}
    cols.update({f"rho_{i + 1}": meas.rho[:, i] for i in range(m)})
    if meas.has_tracker.any():
        q = np.full((len(meas), 4), np.nan)
        has = meas.has_tracker
        q[has] = Rotation.from_matrix(meas.tracker_rotations[has]).as_quat(scalar_first=True)
        for j, c in enumerate(POSE_COLUMNS[:3]):
            cols[c] = meas.tracker_positions[:, j]
        for j, c in enumerate(POSE_COLUMNS[3:]):
            cols[c] = q[:, j]
    if meas.tensions is not None:
        cols.update({f"tau_{i + 1}": meas.tensions[:, i] for i in range(m)})
    cols["set"] = list(meas.sets)
    return pd.DataFrame(cols)


def save_measurements(meas: Measurements, path) -> Path:
    """Write a measurements CSV that load_measurements reads back."""
    return atomic_write(path, measurements_to_frame(meas).to_csv(index=False, float_format="%.15g", na_rep=""))


def save_poses(path, ids, positions, rotations, residual_rms) -> Path:
    """The FK output format: config,x,y,z,qw,qx,qy,qz,residual_rms (m)."""
    q = Rotation.from_matrix(np.reshape(rotations, (-1, 3, 3))).as_quat(scalar_first=True)
    frame = pd.DataFrame({"config": list(ids)})
    for j, c in enumerate(POSE_COLUMNS[:3]):
        frame[c] = np.asarray(positions)[:, j]
    for j, c in enumerate(POSE_COLUMNS[3:]):
        frame[c] = q[:, j]
    frame["residual_rms"] = residual_rms
    return atomic_write(path, frame.to_csv(index=False, float_format="%.12g"))


# ---------------------------------------------------------------- truth TOML (simulator output)

def save_truth(path, robot: Robot, ids, positions, rotations, outliers: list[dict]) -> Path:
    """The simulator's truth: the true robot (a valid robot file), true poses and the outliers made."""
    q = Rotation.from_matrix(np.reshape(rotations, (-1, 3, 3))).as_quat(scalar_first=True)
    poses = [
        {"config": c, "position": [float(v) for v in p], "quaternion": [float(v) for v in qq]}
        for c, p, qq in zip(ids, positions, q)
    ]
    return save_robot(robot, path, extra={"outliers": outliers, "poses": poses})


def load_truth(path):
    """(robot, {config: (P, R)}, outliers) from a truth file written by save_truth."""
    robot = load_robot(path)
    poses = {
        p["config"]: (np.array(p["position"]), Rotation.from_quat(p["quaternion"], scalar_first=True).as_matrix())
        for p in robot.extra.get("poses", [])
    }
    return robot, poses, list(robot.extra.get("outliers", []))
