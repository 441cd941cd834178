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
from .robot import Robot, Uncertainty, Workspace

QUATERNION_TOLERANCE = 1e-3
POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
ROBOT_KEYS = {"name", "platform_mass", "tension_min", "tension_max", "cables", "uncertainty",
              "home", "workspace", "stiffness", "linear_mass"}
CABLE_KEYS = {"anchor", "attachment", "offset", "pulley_radius", "pulley_axis", "stiffness", "linear_mass"}
WORKSPACE_KEYS = {"min", "max", "rotation_deg"}
UNCERTAINTY_KEYS = set(Uncertainty.FIELDS) | set(Uncertainty.OPTIONAL_FIELDS)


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


def _table_line(text: str, table: str, key: str) -> int | None:
    """Line (1-based) of ``key`` inside the [table] table."""
    inside = False
    for n, line in enumerate(text.splitlines(), 1):
        if re.match(r"\s*\[", line):
            inside = re.match(rf"\s*\[{re.escape(table)}\]", line) is not None
        elif inside and re.match(rf"\s*{re.escape(key)}\s*=", line):
            return n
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
    pulley_radius, pulley_axis = _pulleys(cables, path, where)
    stiffness = _per_cable(doc, cables, "stiffness", path, where)
    linear_mass = _per_cable(doc, cables, "linear_mass", path, where)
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
    for key in Uncertainty.OPTIONAL_FIELDS:
        if key in unc:
            line = _table_line(text, "uncertainty", key)
            values[key] = _number(unc[key], path, f"line {line}, uncertainty.{key}" if line else f"uncertainty.{key}", positive=True)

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
    workspace = _workspace(doc.get("workspace"), text, path)
    home = doc.get("home")
    if home is not None:
        home = _vector3(home, path, where(None, "home"))
        if workspace is not None and not workspace.contains(home):
            raise InputError(path, where(None, "home"), f"{home.tolist()} is outside the [workspace] box "
                             f"{workspace.min.tolist()} to {workspace.max.tolist()}")
    return Robot(
        name=name,
        anchors=anchors,
        attachments=np.array(attachments),
        offsets=np.array(offsets),
        uncertainty=Uncertainty(**values),
        platform_mass=mass,
        tension_min=t_min,
        tension_max=t_max,
        pulley_radius=pulley_radius,
        pulley_axis=pulley_axis,
        home=home,
        workspace=workspace,
        stiffness=stiffness,
        linear_mass=linear_mass,
        extra={k: v for k, v in doc.items() if k not in ROBOT_KEYS},
    )


def _pulleys(cables: list[dict], path, where):
    """(pulley_radius (m,), pulley_axis (m, 3)) from the cables' optional pulley keys, or (None, None)."""
    if not any("pulley_radius" in c or "pulley_axis" in c for c in cables):
        return None, None
    radius, axis = np.zeros(len(cables)), np.zeros((len(cables), 3))
    for k, cable in enumerate(cables, 1):
        has_r, has_v = "pulley_radius" in cable, "pulley_axis" in cable
        if has_r != has_v:
            given, missing = ("pulley_radius", "pulley_axis") if has_r else ("pulley_axis", "pulley_radius")
            raise InputError(path, where(k, given), f"cable {k} has '{given}' but no '{missing}': a pulley needs both")
        if not has_r:
            continue
        radius[k - 1] = _number(cable["pulley_radius"], path, where(k, "pulley_radius"), positive=True)
        v = _vector3(cable["pulley_axis"], path, where(k, "pulley_axis"))
        norm = np.linalg.norm(v)
        if norm < 1e-12:
            raise InputError(path, where(k, "pulley_axis"), f"{cable['pulley_axis']!r} is the zero vector: the swivel axis needs a direction")
        axis[k - 1] = v / norm
    return radius, axis


def _per_cable(doc: dict, cables: list[dict], key: str, path, where) -> np.ndarray | None:
    """A positive per-cable property given once at top level, per cable, or both (per cable wins)."""
    top = doc.get(key)
    if top is not None:
        top = _number(top, path, where(None, key), positive=True)
    if top is None and not any(key in c for c in cables):
        return None
    out = np.empty(len(cables))
    for k, cable in enumerate(cables, 1):
        if key in cable:
            out[k - 1] = _number(cable[key], path, where(k, key), positive=True)
        elif top is None:
            first = next(j for j, c in enumerate(cables, 1) if key in c)
            raise InputError(path, f"cable {k}", f"cable {k} has no '{key}' but cable {first} has: give it for every cable, or once at top level")
        else:
            out[k - 1] = top
    return out


def _workspace(table, text: str, path) -> Workspace | None:
    """The optional [workspace] table: min and max corners (m), optional rotation_deg."""
    if table is None:
        return None

    def where(key):
        line = _table_line(text, "workspace", key)
        return f"line {line}, workspace.{key}" if line else f"workspace.{key}"

    if not isinstance(table, dict):
        raise InputError(path, "workspace", "is not a table: write [workspace] with min = [x, y, z] and max = [x, y, z]")
    for key in table:
        if key not in WORKSPACE_KEYS:
            raise InputError(path, where(key), f"unknown key; [workspace] takes {', '.join(sorted(WORKSPACE_KEYS))}")
    for key in ("min", "max"):
        if key not in table:
            raise InputError(path, "workspace", f"[workspace] has no '{key}'")
    low, high = _vector3(table["min"], path, where("min")), _vector3(table["max"], path, where("max"))
    if not (low < high).all():
        axis = "xyz"[int(np.flatnonzero(low >= high)[0])]
        raise InputError(path, where("max"), f"max.{axis} must exceed min.{axis}")
    rotation = table.get("rotation_deg")
    if rotation is not None:
        rotation = _number(rotation, path, where("rotation_deg"), nonnegative=True)
    return Workspace(low, high, rotation)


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
    if robot.home is not None:
        doc["home"] = [float(v) for v in robot.home]
    doc["cables"] = [
        {"anchor": [float(v) for v in a], "attachment": [float(v) for v in b], "offset": float(dl)}
        for a, b, dl in zip(robot.anchors, robot.attachments, robot.offsets)
    ]
    if robot.pulley_radius is not None:
        for cable, r, v in zip(doc["cables"], robot.pulley_radius, robot.pulley_axis):
            if r > 0:
                cable["pulley_radius"], cable["pulley_axis"] = float(r), [float(x) for x in v]
    for key in ("stiffness", "linear_mass"):
        values = getattr(robot, key)
        if values is None:
            continue
        if np.all(values == values[0]):
            doc[key] = float(values[0])
        else:
            for cable, x in zip(doc["cables"], values):
                cable[key] = float(x)
    if robot.workspace is not None:
        w = robot.workspace
        doc["workspace"] = {"min": [float(v) for v in w.min], "max": [float(v) for v in w.max]}
        if w.rotation_deg is not None:
            doc["workspace"]["rotation_deg"] = float(w.rotation_deg)
    doc["uncertainty"] = {k: float(getattr(robot.uncertainty, k)) for k in Uncertainty.FIELDS}
    doc["uncertainty"].update({k: float(getattr(robot.uncertainty, k)) for k in Uncertainty.OPTIONAL_FIELDS
                               if getattr(robot.uncertainty, k) is not None})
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


def save_poses(path, ids, positions, rotations, residual_rms, consistent=None) -> Path:
    """The FK output format: config,x,y,z,qw,qx,qy,qz,residual_rms (m), and with ``consistent``
    (FKResult.consistent) a column consistent: true, or false where FK converged to a residual
    inconsistent with σ_cable_length."""
    q = Rotation.from_matrix(np.reshape(rotations, (-1, 3, 3))).as_quat(scalar_first=True)
    frame = pd.DataFrame({"config": list(ids)})
    for j, c in enumerate(POSE_COLUMNS[:3]):
        frame[c] = np.asarray(positions)[:, j]
    for j, c in enumerate(POSE_COLUMNS[3:]):
        frame[c] = q[:, j]
    frame["residual_rms"] = residual_rms
    if consistent is not None:
        frame["consistent"] = np.where(np.asarray(consistent, bool), "true", "false")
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
