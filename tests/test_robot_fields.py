"""The robot file's optional fields (issue 11): pulleys, home, workspace, stiffness, linear mass and
their uncertainties: read, validated with file, line, cable and key, kept, and written back."""

import numpy as np
import pytest

from conftest import run_cli
from factorgraph_cal.files.io import InputError, load_robot, save_robot


def cables(n=6, extra=None):
    extra = extra or {}
    out = ""
    for i in range(n):
        out += (
            f"[[cables]]\nanchor = [{i}.0, 0.0, 3.0]\nattachment = [0.1, 0.0, 0.0]\noffset = 0.5\n"
            + extra.get(i + 1, "")
        )
    return out


UNC = (
    "[uncertainty]\nanchor = 0.02\nattachment = 0.01\noffset = 0.1\ncable_length = 0.0005\n"
    "tracker_position = 0.0005\ntracker_rotation = 0.001\n"
)
PULLEY = "pulley_radius = 0.045\npulley_axis = [0, 0, 2]\n"
WORKSPACE = "[workspace]\nmin = [-1.0, -1.0, 0.5]\nmax = [1.0, 1.0, 2.5]\nrotation_deg = 10\n"


def write(tmp_path, text):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def test_fields_are_read_kept_and_written_back(tmp_path):
    text = (
        "home = [0.0, 0.0, 1.5]\nstiffness = 90000.0\nlinear_mass = 0.007\n"
        + cables(extra={1: PULLEY, 3: PULLEY.replace("[0, 0, 2]", "[0, 0, -1]") + "stiffness = 300000.0\n"})
        + WORKSPACE
        + UNC
        + "pulley_radius = 0.0005\nstiffness = 0.05\ntension = 1.5\n"
    )
    robot = load_robot(write(tmp_path, text))
    np.testing.assert_array_equal(robot.pulley_radius, [0.045, 0, 0.045, 0, 0, 0])
    np.testing.assert_array_equal(robot.pulley_axis[[0, 2]], [[0, 0, 1], [0, 0, -1]])  # normalised
    assert not robot.pulley_axis[[1, 3, 4, 5]].any()
    np.testing.assert_array_equal(robot.stiffness, [9e4, 9e4, 3e5, 9e4, 9e4, 9e4])
    np.testing.assert_array_equal(robot.linear_mass, [0.007] * 6)
    np.testing.assert_array_equal(robot.home, [0, 0, 1.5])
    np.testing.assert_array_equal(robot.workspace.min, [-1, -1, 0.5])
    assert robot.workspace.rotation_deg == 10 and robot.has_pulleys
    assert (robot.uncertainty.pulley_radius, robot.uncertainty.stiffness, robot.uncertainty.tension) == (
        0.0005,
        0.05,
        1.5,
    )
    np.testing.assert_array_equal(robot.home_position(), [0, 0, 1.5])
    save_robot(robot, tmp_path / "again.toml")
    again = load_robot(tmp_path / "again.toml")
    for key in ("pulley_radius", "pulley_axis", "stiffness", "linear_mass", "home"):
        np.testing.assert_array_equal(getattr(again, key), getattr(robot, key))
    np.testing.assert_array_equal(again.workspace.max, robot.workspace.max)
    assert again.workspace.rotation_deg == 10 and again.uncertainty == robot.uncertainty


def test_robot_without_the_fields_is_as_before(tmp_path):
    robot = load_robot(write(tmp_path, cables() + UNC))
    assert (
        robot.pulley_radius is None
        and robot.pulley_axis is None
        and robot.home is None
        and robot.workspace is None
    )
    assert robot.stiffness is None and robot.linear_mass is None and not robot.has_pulleys
    assert (
        robot.uncertainty.pulley_radius is None
        and robot.uncertainty.stiffness is None
        and robot.uncertainty.tension is None
    )
    save_robot(robot, tmp_path / "again.toml")
    text = (tmp_path / "again.toml").read_text()
    assert not any(
        k in text for k in ("pulley", "home", "workspace", "stiffness", "linear_mass", "tension =")
    )


BAD = {
    "radius without axis": (
        cables(extra={2: "pulley_radius = 0.05\n"}) + UNC,
        "line 9, cable 2, pulley_radius: cable 2 has 'pulley_radius' but no 'pulley_axis'",
    ),
    "axis without radius": (
        cables(extra={1: "pulley_axis = [0, 0, 1]\n"}) + UNC,
        "line 5, cable 1, pulley_axis: cable 1 has 'pulley_axis' but no 'pulley_radius'",
    ),
    "zero axis": (
        cables(extra={1: "pulley_radius = 0.05\npulley_axis = [0, 0, 0]\n"}) + UNC,
        "line 6, cable 1, pulley_axis: [0, 0, 0] is the zero vector",
    ),
    "negative radius": (
        cables(extra={1: "pulley_radius = -0.05\npulley_axis = [0, 0, 1]\n"}) + UNC,
        "line 5, cable 1, pulley_radius: -0.05 must be positive",
    ),
    "axis not a vector": (
        cables(extra={1: "pulley_radius = 0.05\npulley_axis = [0, 1]\n"}) + UNC,
        "line 6, cable 1, pulley_axis: [0, 1] is not a list of 3 numbers",
    ),
    "home not a vector": (
        "home = [0, 1]\n" + cables() + UNC,
        "line 1, home: [0, 1] is not a list of 3 numbers",
    ),
    "home outside the workspace": (
        "home = [0, 0, 3]\n" + cables() + WORKSPACE + UNC,
        "line 1, home: [0.0, 0.0, 3.0] is outside the [workspace] box",
    ),
    "workspace max below min": (
        cables() + WORKSPACE.replace("max = [1.0, 1.0, 2.5]", "max = [1.0, -2.0, 2.5]") + UNC,
        "line 27, workspace.max: max.y must exceed min.y",
    ),
    "workspace without max": (
        cables() + "[workspace]\nmin = [0, 0, 0]\n" + UNC,
        "workspace: [workspace] has no 'max'",
    ),
    "workspace unknown key": (
        cables() + WORKSPACE + "centre = [0, 0, 1]\n" + UNC,
        "line 29, workspace.centre: unknown key",
    ),
    "workspace negative rotation": (
        cables() + WORKSPACE.replace("rotation_deg = 10", "rotation_deg = -1") + UNC,
        "line 28, workspace.rotation_deg: -1 must not be negative",
    ),
    "stiffness not positive": ("stiffness = 0\n" + cables() + UNC, "line 1, stiffness: 0 must be positive"),
    "stiffness on some cables only": (
        cables(extra={2: "stiffness = 9e4\n"}) + UNC,
        "cable 1: cable 1 has no 'stiffness' but cable 2 has",
    ),
    "linear mass not a number": (
        "linear_mass = 0.007\n" + cables(extra={3: 'linear_mass = "heavy"\n'}) + UNC,
        "cable 3, linear_mass: 'heavy' is not a number",
    ),
    "uncertainty pulley radius": (
        cables() + UNC + "pulley_radius = -1e-3\n",
        "line 32, uncertainty.pulley_radius: -0.001 must be positive",
    ),
    "uncertainty tension": (
        cables() + UNC + "tension = 0\n",
        "line 32, uncertainty.tension: 0 must be positive",
    ),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_field(tmp_path, case):
    text, message = BAD[case]
    path = write(tmp_path, text)
    with pytest.raises(InputError) as err:
        load_robot(path)
    assert message in str(err.value) and str(path) in str(err.value), str(err.value)


def test_bad_field_from_the_cli(tmp_path):
    path = write(tmp_path, cables(extra={2: "pulley_radius = 0.05\n"}) + UNC)
    run = run_cli("fk", path, tmp_path / "m.csv")
    assert (
        run.returncode == 2
        and run.stderr.strip().count("\n") == 0
        and "pulley_axis" in run.stderr
        and "Traceback" not in run.stderr
    )
