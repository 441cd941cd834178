"""Every bad input gives one line naming file, place and reason, and exit code 2 from the CLI."""
import numpy as np
import pandas as pd
import pytest

from conftest import REELAX8, run_cli
from factorgraph_cal.io import (
    InputError, load_measurements, load_robot, save_robot, save_measurements,
)
from factorgraph_cal.simulate import simulate

GOOD_ROBOT = REELAX8.read_text()


def test_robot_round_trip(tmp_path, reelax8):
    save_robot(reelax8, tmp_path / "r.toml")
    again = load_robot(tmp_path / "r.toml")
    np.testing.assert_array_equal(again.anchors, reelax8.anchors)
    np.testing.assert_array_equal(again.offsets, reelax8.offsets)
    assert again.uncertainty == reelax8.uncertainty and again.platform_mass == reelax8.platform_mass


def _cables(n):
    return "".join(f"[[cables]]\nanchor = [{i}.0, 0.0, 3.0]\nattachment = [0.1, 0.0, 0.0]\noffset = 0.5\n" for i in range(n))


UNC = "[uncertainty]\nanchor = 0.02\nattachment = 0.01\noffset = 0.1\ncable_length = 0.0005\ntracker_position = 0.0005\ntracker_rotation = 0.001\n"

BAD_ROBOTS = {
    "fewer than 6": (_cables(5) + UNC, "fewer than 6 cables (5)"),
    "missing uncertainty entry": (_cables(6) + UNC.replace("offset = 0.1\n", ""), "[uncertainty] has no 'offset'"),
    "no uncertainty table": (_cables(6), "missing [uncertainty] table"),
    "coinciding anchors": (_cables(6).replace("anchor = [1.0, 0.0, 3.0]", "anchor = [0.0, 0.0, 3.0]") + UNC, "line 6, cable 2, anchor: cables 1 and 2 have the same anchor"),
    "anchor not a vector": (_cables(6).replace("anchor = [2.0, 0.0, 3.0]", "anchor = [2.0, 0.0]") + UNC, "line 10, cable 3, anchor: [2.0, 0.0] is not a list of 3 numbers"),
    "offset not a number": (_cables(6).replace("offset = 0.5", 'offset = "x"', 1) + UNC, "line 4, cable 1, offset: 'x' is not a number"),
    "non-finite": (_cables(6).replace("offset = 0.5", "offset = nan", 1) + UNC, "cable 1, offset: nan is not finite"),
    "not TOML": ("[[cables]\n", "not valid TOML"),
    "negative sigma": (_cables(6) + UNC.replace("anchor = 0.02", "anchor = -0.02"), "uncertainty.anchor: -0.02 must be positive"),
}


@pytest.mark.parametrize("case", BAD_ROBOTS)
def test_bad_robot_file(tmp_path, case):
    text, message = BAD_ROBOTS[case]
    path = tmp_path / "robot.toml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_robot(path)
    assert message in str(err.value) and str(path) in str(err.value)
    run = run_cli("fk", path, tmp_path / "m.csv")
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and message in run.stderr and "Traceback" not in run.stderr


@pytest.fixture()
def good_csv(tmp_path, reelax8):
    data = simulate(reelax8, configs=6, validation=2, outliers=0, seed=1)
    path = tmp_path / "m.csv"
    save_measurements(data.measurements, path)
    return path


def _edit(path, fn):
    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    frame = fn(frame)
    frame.to_csv(path, index=False)
    return path


def _set(row, col, value):
    def fn(f):
        f.loc[row, col] = value
        return f
    return fn


BAD_CSV = {
    "missing cable": (lambda f: f.drop(columns="rho_8"), "column rho_8: missing cable length column: the robot has 8 cables"),
    "extra cable": (lambda f: f.assign(rho_9="1.0"), "column rho_9: extra cable column: the robot has 8 cables"),
    "non-numeric": (_set(2, "rho_3", "abc"), "row 3 (line 4), column rho_3: 'abc' is not a number"),
    "nan": (_set(0, "rho_1", "nan"), "row 1 (line 2), column rho_1: 'nan' is not finite"),
    "infinite": (_set(1, "x", "inf"), "row 2 (line 3), column x: 'inf' is not finite"),
    "negative length": (_set(4, "rho_5", "-0.2"), "row 5 (line 6), column rho_5: negative value -0.2"),
    "duplicate id": (_set(3, "config", "c001"), "row 4 (line 5), column config: duplicate configuration id 'c001' (first at row 1)"),
    "bad quaternion": (_set(1, "qw", "0.9"), "row 2 (line 3), column qw: quaternion norm"),
    "partial pose": (_set(2, "qz", ""), "row 3 (line 4), column qz: incomplete tracker pose"),
    "bad set": (_set(0, "set", "training"), "row 1 (line 2), column set: 'training' is not one of identification, validation"),
    "no config column": (lambda f: f.drop(columns="config"), "column config: missing"),
    "pose column missing": (lambda f: f.drop(columns="qx"), "column qx: missing"),
    "empty length": (_set(0, "rho_2", ""), "row 1 (line 2), column rho_2: empty value"),
}


@pytest.mark.parametrize("case", BAD_CSV)
def test_bad_measurements(good_csv, case):
    fn, message = BAD_CSV[case]
    _edit(good_csv, fn)
    with pytest.raises(InputError) as err:
        load_measurements(good_csv, 8)
    assert message in str(err.value) and str(good_csv) in str(err.value)
    run = run_cli("fk", REELAX8, good_csv)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and message in run.stderr and "Traceback" not in run.stderr


def test_small_quaternion_deviation_is_normalised(good_csv):
    frame = pd.read_csv(good_csv)
    q = frame.loc[0, ["qw", "qx", "qy", "qz"]].to_numpy(float) * 1.0005
    frame.loc[0, ["qw", "qx", "qy", "qz"]] = q
    frame.to_csv(good_csv, index=False)
    R = load_measurements(good_csv, 8).tracker_rotations[0]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_optional_columns_and_unknown_columns(good_csv):
    _edit(good_csv, lambda f: f.drop(columns=[c for c in f.columns if c[:4] in ("tau_", "set") or c in "x y z qw qx qy qz".split()]).assign(operator="ana"))
    meas = load_measurements(good_csv, 8)
    assert not meas.has_tracker.any() and meas.tensions is None and (meas.sets == "identification").all()


def test_missing_file_is_one_line(tmp_path):
    run = run_cli("fk", REELAX8, tmp_path / "nope.csv")
    assert run.returncode == 2 and "no such file" in run.stderr and "Traceback" not in run.stderr
