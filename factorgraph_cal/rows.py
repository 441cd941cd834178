"""Measurement rows that arrive one at a time: JSON objects (the service, JSON lines on stdin) or
CSV lines under a header (stdin). The one parser of the `stream` command and the service.

A row is validated as a measurements CSV row (io.measurements_from_frame, README format: target
columns tj_x… for the robot's [[targets]] only), then at the door: a printable configuration id of at most MAX_CONFIG_ID characters, physically possible
values (io.check_physical). Every refusal is an InputError naming the row and the column.
"""
from __future__ import annotations

import csv
import json

import pandas as pd

from .io import TARGET_COLUMN, InputError, check_physical, measurements_from_frame
from .limits import MAX_CONFIG_ID
from .measurements import Measurements
from .robot import Robot


def _text(value, where: str, row: int, column: str) -> str:
    text = "" if value is None else str(value)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise InputError(where, f"row {row}, column {column}", "not valid Unicode text (a lone surrogate)") from None
    return text


def measurements_from_rows(rows: list[dict], robot: Robot, where: str = "request") -> Measurements:
    """Validated Measurements of ``rows`` ({column: value}, the measurements CSV's columns) for ``robot``."""
    if not rows:
        raise InputError(where, "configurations", "no configurations given")
    for i, r in enumerate(rows, 1):
        if not isinstance(r, dict):
            raise InputError(where, f"row {i}", "a row is an object of column: value")
        for k in r:
            _text(k, where, i, "name")
    columns = list(dict.fromkeys(str(k) for r in rows for k in r))
    cells = [{c: _text(r.get(c), where, i, c) for c in columns} for i, r in enumerate(rows, 1)]
    meas = measurements_from_frame(pd.DataFrame(cells, columns=columns, dtype=str), robot.m, where, lines=False, targets=robot.n_targets)
    for i, c in enumerate(meas.ids, 1):
        if len(c) > MAX_CONFIG_ID:
            raise InputError(where, f"row {i}, column config", f"configuration id of {len(c)} characters (at most {MAX_CONFIG_ID})")
        if not c.isprintable():
            raise InputError(where, f"row {i}, column config", f"configuration id {c!r} has characters that are not printable")
    check_physical(meas, robot, where, lines=False)
    if meas.target_points is not None and robot.uncertainty.tracker_point is None:
        column = next(c for c in columns if TARGET_COLUMN.fullmatch(c))
        raise InputError(where, f"column {column}", "target points need [uncertainty] tracker_point (m) in the session's robot file")
    return meas


class LineReader:
    """Lines of a stream: a CSV header then CSV rows, or JSON objects (one per line), mixed freely."""

    def __init__(self, robot: Robot, name: str = "stdin"):
        self.robot, self.name = robot, name
        self.header: list[str] | None = None

    def parse(self, n: int, line: str) -> Measurements | None:
        """Line n's configuration; None for a blank line or the CSV header. InputError otherwise."""
        line = line.strip()
        if not line:
            return None
        if line.startswith("{"):
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise InputError(self.name, f"line {n}", f"malformed JSON: {exc.msg}") from None
        elif self.header is None:
            self.header = [c.strip() for c in next(csv.reader([line]))]
            return None
        else:
            cells = [c.strip() for c in next(csv.reader([line]))]
            if len(cells) != len(self.header):
                raise InputError(self.name, f"line {n}", f"{len(cells)} cells for {len(self.header)} columns")
            row = dict(zip(self.header, cells))
        return measurements_from_rows([row], self.robot, f"{self.name} line {n}")
