"""CASPR model files: import, export, the round trip and every refusal, on files written here in
CASPR's format (its templates' elements and layout)."""

import subprocess
import sys

import numpy as np
import pytest

from factorgraph_cal.files.caspr import export_caspr, import_caspr, read_model
from factorgraph_cal.files.io import InputError, load_robot, robot_to_dict

# An 8-cable spatial robot (IPAnema-like: a 4 m × 3 m × 3 m frame, anchors at its corners).
FRAME = [
    (-2.0, -1.5, 3.0),
    (2.0, -1.5, 3.0),
    (2.0, 1.5, 3.0),
    (-2.0, 1.5, 3.0),
    (-2.0, -1.5, 0.0),
    (2.0, -1.5, 0.0),
    (2.0, 1.5, 0.0),
    (-2.0, 1.5, 0.0),
]
PLATFORM = [
    (-0.2, -0.15, 0.1),
    (0.2, -0.15, 0.1),
    (0.2, 0.15, 0.1),
    (-0.2, 0.15, 0.1),
    (-0.2, -0.15, -0.1),
    (0.2, -0.15, -0.1),
    (0.2, 0.15, -0.1),
    (-0.2, 0.15, -0.1),
]
# A suspended robot (CoGiRo-like: every anchor on top at 5.4 m).
TOP = [
    (-7.18, -5.44, 5.39),
    (-7.46, -5.15, 5.40),
    (-7.39, 5.19, 5.40),
    (-7.10, 5.48, 5.41),
    (7.24, 5.38, 5.41),
    (7.52, 5.09, 5.42),
    (7.45, -5.25, 5.39),
    (7.16, -5.53, 5.40),
]
HANG = [
    (0.50, -0.49, 0.0),
    (-0.51, 0.35, 1.0),
    (-0.50, -0.27, 0.0),
    (0.50, 0.36, 1.0),
    (-0.50, 0.49, 0.0),
    (0.50, -0.34, 1.0),
    (0.50, 0.28, 0.0),
    (-0.50, -0.35, 1.0),
]


def v(p):
    return " ".join(repr(float(x)) for x in p)


def cable_xml(name, anchor, attachment, kind="cable_ideal", reference="joint", pulley=None, link=1, extra=""):
    frame = (
        f"<base_rotating_pulley><fixed_location>{v(anchor)}</fixed_location><pulley_radius>{pulley[0]!r}</pulley_radius>"
        f"<cable_entry_vector>{v(pulley[1])}</cable_entry_vector></base_rotating_pulley>"
        if pulley
        else f"<attachment><link>0</link><location>{v(anchor)}</location></attachment>"
    )
    return (
        f'<{kind} name="{name}" attachment_reference="{reference}"><properties><force_min>10.0</force_min>'
        f"<force_max>500.0</force_max></properties><attachments>{frame}{extra}"
        f"<attachment><link>{link}</link><location>{v(attachment)}</location></attachment></attachments></{kind}>"
    )


def cables_file(
    tmp_path,
    anchors,
    attachments,
    name="robot_cables.xml",
    set_id="original",
    override=None,
    pulleys=None,
    doctype=True,
):
    cables = []
    for i, (a, b) in enumerate(zip(anchors, attachments)):
        pulley = None if pulleys is None else pulleys[i]
        cables.append((override or {}).get(i) or cable_xml(f"cable {i + 1}", a, b, pulley=pulley))
    head = '<?xml version="1.0" encoding="utf-8"?>\n' + (
        '<!DOCTYPE cables SYSTEM "../../../templates/cables.dtd">\n' if doctype else ""
    )
    path = tmp_path / name
    path.write_text(
        f'{head}<cables default_cable_set="{set_id}">\n<cable_set id="{set_id}">\n'
        + "\n".join(cables)
        + "\n</cable_set>\n</cables>\n"
    )
    return path


def bodies_file(
    tmp_path,
    q_initial="0 0 1.5 0 0 0",
    limits=' q_min="-1 -0.8 0.5 -0.2 -0.2 -0.3" q_max="1 0.8 2.5 0.2 0.2 0.3"',
    mass="12.5",
    com="0 0 0",
    links=1,
    joint="SPATIAL_EULER_XYZ",
):
    link = "".join(
        [
            '<link_rigid num="{n}" name="platform">',
            f'<joint type="{joint}" q_initial="{q_initial}"{limits}/>',
            f"<physical><mass>{mass}</mass><com_location>{com}</com_location>",
            "<end_location>0 0 0</end_location>",
            '<inertia ref="com"><Ixx>1</Ixx><Iyy>1</Iyy><Izz>1</Izz>',
            "<Ixy>0</Ixy><Ixz>0</Ixz><Iyz>0</Iyz></inertia></physical>",
            "<parent><num>0</num><location>0 0 0</location></parent></link_rigid>",
        ]
    )
    path = tmp_path / "robot_bodies.xml"
    body = "".join(link.format(n=n + 1) for n in range(links))
    path.write_text(
        '<?xml version="1.0" encoding="utf-8"?>\n<!DOCTYPE bodies_system SYSTEM'
        ' "../bodies.dtd">\n<bodies_system><links display_range="-2 2 -2 2 0 3" view_angle="-37'
        f' 32">{body}</links></bodies_system>\n'
    )
    return path


PULLEYS = [(0.03, (0.0, 0.0, -1.0 if z > 1 else 1.0)) for (_, _, z) in FRAME]


def test_spatial_robot_imports_with_every_field(tmp_path):
    out = import_caspr(cables_file(tmp_path, FRAME, PLATFORM), tmp_path / "robot.toml", bodies_file(tmp_path))
    robot = load_robot(out)
    np.testing.assert_array_equal(robot.anchors, FRAME)
    np.testing.assert_array_equal(robot.attachments, PLATFORM)
    np.testing.assert_array_equal(robot.offsets, np.zeros(8))
    assert (robot.tension_min, robot.tension_max, robot.platform_mass) == (10.0, 500.0, 12.5)
    np.testing.assert_array_equal(robot.home, [0, 0, 1.5])
    np.testing.assert_array_equal(robot.workspace.min, [-1, -0.8, 0.5])
    np.testing.assert_array_equal(robot.workspace.max, [1, 0.8, 2.5])
    assert robot.workspace.rotation_deg == pytest.approx(np.degrees(0.3))
    text = out.read_text()
    assert text.count("set this") >= 7  # the offsets and every [uncertainty] default are marked


def test_pulleys_import(tmp_path):
    out = import_caspr(cables_file(tmp_path, FRAME, PLATFORM, pulleys=PULLEYS), tmp_path / "robot.toml")
    robot = load_robot(out)
    np.testing.assert_array_equal(robot.pulley_radius, [0.03] * 8)
    np.testing.assert_array_equal(robot.pulley_axis, [p[1] for p in PULLEYS])
    np.testing.assert_array_equal(robot.anchors, FRAME)  # with a pulley the anchor is its fixed entry point F


def test_com_reference_adds_the_centre_of_mass(tmp_path):
    override = {0: cable_xml("cable 1", FRAME[0], PLATFORM[0], reference="com")}
    path = cables_file(tmp_path, FRAME, PLATFORM, override=override)
    model = read_model(path, bodies_file(tmp_path, com="0.01 -0.02 0.05"))
    np.testing.assert_allclose(model.cables[0].attachment, np.add(PLATFORM[0], [0.01, -0.02, 0.05]))
    np.testing.assert_array_equal(model.cables[1].attachment, PLATFORM[1])


@pytest.mark.parametrize("case", ["spatial", "pulleys", "suspended"])
def test_round_trip_is_identical(tmp_path, case):
    anchors, attachments = (TOP, HANG) if case == "suspended" else (FRAME, PLATFORM)
    cables = cables_file(tmp_path, anchors, attachments, pulleys=PULLEYS if case == "pulleys" else None)
    bodies = (
        bodies_file(tmp_path, q_initial="0 0 2.0 0 0 0", mass="91.058")
        if case == "suspended"
        else bodies_file(tmp_path)
    )
    first = load_robot(import_caspr(cables, tmp_path / "first.toml", bodies))
    c2, b2 = export_caspr(first, tmp_path / "exported")
    assert "calibrated" in c2.read_text()
    second = load_robot(import_caspr(c2, tmp_path / "second.toml", b2))
    assert robot_to_dict(second) == robot_to_dict(first)


def test_export_keeps_identified_values_exactly(tmp_path):
    robot = load_robot(
        import_caspr(cables_file(tmp_path, FRAME, PLATFORM), tmp_path / "r.toml", bodies_file(tmp_path))
    )
    rng = np.random.default_rng(3)
    identified = robot.with_parameters(anchors=robot.anchors + rng.normal(0, 0.01, (8, 3)))
    c, b = export_caspr(identified, tmp_path / "out")
    back = read_model(c, b)
    np.testing.assert_array_equal(
        [x.anchor for x in back.cables], identified.anchors
    )  # repr floats: bit-exact


def refused(tmp_path, cables, bodies=None):
    with pytest.raises(InputError) as info:
        import_caspr(cables, tmp_path / "robot.toml", bodies)
    assert not (tmp_path / "robot.toml").exists()  # nothing half-written
    return str(info.value)


def test_refuses_a_multi_link_body(tmp_path):
    message = refused(tmp_path, cables_file(tmp_path, FRAME, PLATFORM), bodies_file(tmp_path, links=2))
    assert "robot_bodies.xml" in message and "2 moving links" in message


def test_refuses_a_cable_on_another_link(tmp_path):
    override = {2: cable_xml("cable 3", FRAME[2], PLATFORM[2], link=2)}
    message = refused(tmp_path, cables_file(tmp_path, FRAME, PLATFORM, override=override))
    assert "cable_ideal 'cable 3'" in message and "link 2" in message


def test_refuses_other_cable_kinds(tmp_path):
    override = {4: cable_xml("cable 5", FRAME[4], PLATFORM[4], kind="cable_vsd_flexure_linear")}
    message = refused(tmp_path, cables_file(tmp_path, FRAME, PLATFORM, override=override))
    assert "<cable_vsd_flexure_linear> is not supported" in message and "'cable 5'" in message


def test_refuses_com_reference_without_bodies(tmp_path):
    override = {0: cable_xml("cable 1", FRAME[0], PLATFORM[0], reference="com")}
    message = refused(tmp_path, cables_file(tmp_path, FRAME, PLATFORM, override=override))
    assert "--bodies" in message and "'cable 1'" in message


def test_refuses_multi_segment_routing(tmp_path):
    via = "<attachment><link>0</link><location>0 0 4</location></attachment>"
    override = {1: cable_xml("cable 2", FRAME[1], PLATFORM[1], extra=via)}
    message = refused(tmp_path, cables_file(tmp_path, FRAME, PLATFORM, override=override))
    assert "3 attachments" in message


def test_refuses_other_joints_and_unknown_sets(tmp_path):
    assert "SPATIAL_QUATERNION" in refused(
        tmp_path, cables_file(tmp_path, FRAME, PLATFORM), bodies_file(tmp_path, joint="SPATIAL_QUATERNION")
    )
    with pytest.raises(InputError, match="no cable_set with id 'other'"):
        read_model(cables_file(tmp_path, FRAME, PLATFORM), cable_set="other")


def test_refuses_entity_expansion(tmp_path):
    path = tmp_path / "bomb_cables.xml"
    path.write_text(
        '<?xml version="1.0"?>\n<!DOCTYPE cables [<!ENTITY a "aaaaaaaaaa"><!ENTITY b'
        ' "&a;&a;&a;&a;&a;&a;">]>\n<cables default_cable_set="s"><cable_set id="s">&b;</cable_set></cables>\n'
    )
    assert "EntitiesForbidden" in refused(tmp_path, path)


def test_refuses_bad_numbers_naming_the_element(tmp_path):
    override = {5: cable_xml("cable 6", FRAME[5], PLATFORM[5]).replace(v(PLATFORM[5]), "0.2 0.15")}
    message = refused(tmp_path, cables_file(tmp_path, FRAME, PLATFORM, override=override))
    assert "'cable 6'" in message and "<location>" in message and "is not 3 numbers" in message


def test_cli_import_and_export(tmp_path):
    cables, bodies = cables_file(tmp_path, FRAME, PLATFORM, pulleys=PULLEYS), bodies_file(tmp_path)
    run = [sys.executable, "-m", "factorgraph_cal.cli"]
    done = subprocess.run(
        run + ["import-caspr", str(cables), "--bodies", str(bodies), "--out", str(tmp_path / "r.toml")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    done = subprocess.run(
        run + ["export-caspr", str(tmp_path / "r.toml"), "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in (tmp_path / "x").iterdir()) == [
        "platform_bodies.xml",
        "platform_cables.xml",
    ]
    bad = subprocess.run(
        run
        + [
            "import-caspr",
            str(cables),
            "--bodies",
            str(bodies_file(tmp_path, links=2)),
            "--out",
            str(tmp_path / "s.toml"),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr
