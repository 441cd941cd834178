"""CASPR model files in and out: the cables and bodies XML of CASPR (the MATLAB CDPR toolbox) read
into a robot file, and an identified robot written back as a CASPR model.

What CASPR calls the model (its templates, `data/model_config/models/...`):
- cables file: ``<cables default_cable_set="ID">`` → ``<cable_set id="ID">`` → one
  ``<cable_ideal name="…" attachment_reference="joint|com">`` per cable with
  ``<properties><force_min>/<force_max>`` and ``<attachments>``: the frame end
  ``<attachment><link>0</link><location>x y z</location>`` or, in its place, a swivelling exit pulley
  ``<base_rotating_pulley><fixed_location>/<pulley_radius>/<cable_entry_vector>``, then the
  platform end ``<attachment><link>1</link><location>…``;
- bodies file: ``<bodies_system><links><link_rigid num="1" name="…">`` with
  ``<joint type="SPATIAL_EULER_XYZ" q_initial="x y z a b g" q_min="…" q_max="…"/>`` (position, then
  XYZ Euler angles in rad) and ``<physical><mass>``, ``<com_location>``.

The robot file takes: anchors (the link-0 location, or the pulley's fixed entry point F), attachments
(link-1 location in the platform's joint frame; with ``attachment_reference="com"`` the location is
relative to the centre of mass, so the bodies file's ``com_location`` is added), the pulleys
(``pulley_radius``, ``pulley_axis`` = the cable entry vector), the tension limits, ``platform_mass``,
``home`` from ``q_initial`` and the ``[workspace]`` box from ``q_min``/``q_max``. CASPR has no cable
length offset: the offsets are written as 0 and an ``[uncertainty]`` table with conservative
defaults, each marked "set this". What the robot file cannot represent is refused naming the element.

XML is read with defusedxml (no entity expansion, no external entities).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import InputError, atomic_write

CALIBRATED_SET = "calibrated"
"""The cable set id of an exported model."""
JOINT_TYPE = "SPATIAL_EULER_XYZ"
"""The one CASPR joint this tool reads and writes: a free 6-DOF platform, q = [x y z a b g]."""
IMPORT_UNCERTAINTY = {
    "anchor": (0.01, "m: a frame measured with a tape; a total station does 1 mm"),
    "attachment": (0.002, "m: from the platform's CAD"),
    "offset": (0.1, "m: the cable length at the encoder's zero, unknown until calibrated"),
    "cable_length": (0.0005, "m: the winch encoder's noise"),
    "tracker_position": (0.0005, "m: a laser tracker's noise per coordinate"),
    "tracker_rotation": (0.001, "rad: the tracker's orientation noise"),
}
"""Conservative defaults of the imported robot's [uncertainty] table: (value, why)."""
PULLEY_RADIUS_UNCERTAINTY = (0.001, "m: the pulley drawing's radius to the cable's centre line")


@dataclass(frozen=True)
class CasprCable:
    """One ``cable_ideal`` of a cable set."""

    name: str
    """CASPR's cable name."""
    anchor: np.ndarray
    """The frame end, base frame (m): the link-0 location, or the pulley's fixed entry point F."""
    attachment: np.ndarray
    """The platform end in the platform's joint frame (m)."""
    force_min: float
    """Lowest admissible tension (N)."""
    force_max: float
    """Highest admissible tension (N)."""
    pulley_radius: float | None
    """Swivelling exit pulley radius (m), None without a pulley."""
    pulley_axis: np.ndarray | None
    """CASPR's ``cable_entry_vector``: the unit direction of the cable entering along the swivel axis."""


@dataclass(frozen=True)
class CasprBody:
    """The platform: the single moving ``link_rigid`` of a bodies file."""

    name: str
    """CASPR's link name."""
    mass: float
    """Platform mass (kg)."""
    com: np.ndarray
    """Centre of mass in the joint frame (m)."""
    q_initial: np.ndarray | None
    """Initial joint coordinates [x y z a b g] (m, rad), or None."""
    q_min: np.ndarray | None
    """Lower joint bounds, or None."""
    q_max: np.ndarray | None
    """Upper joint bounds, or None."""


@dataclass(frozen=True)
class CasprModel:
    """A CASPR model reduced to what a robot file holds."""

    name: str
    """Robot name (the body's name, else the cables file's stem)."""
    cable_set: str
    """The cable set read."""
    cables: list[CasprCable]
    """Its cables, in file order."""
    body: CasprBody | None
    """The platform body, when a bodies file was given."""


# ---------------------------------------------------------------- reading


def _parse(path) -> object:
    """The root element of an XML file, read without entity expansion; InputError when unreadable."""
    import defusedxml.ElementTree as ET
    from defusedxml import DefusedXmlException

    try:
        return ET.parse(str(path)).getroot()
    except FileNotFoundError:
        raise InputError(path, "", "no such file") from None
    except OSError as exc:
        raise InputError(path, "", f"cannot read: {exc.strerror}") from None
    except DefusedXmlException as exc:
        raise InputError(
            path,
            "",
            f"refused: {type(exc).__name__} (entity declarations and external references are not read)",
        ) from None
    except ET.ParseError as exc:
        raise InputError(path, f"line {exc.position[0]}", f"not well-formed XML: {exc}") from None


def _text(element, tag: str, path, where: str) -> str:
    child = element.find(tag)
    if child is None or child.text is None or not child.text.strip():
        raise InputError(path, where, f"no <{tag}>")
    return child.text.strip()


def _numbers(text: str, n: int, path, where: str) -> np.ndarray:
    parts = text.split()
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise InputError(path, where, f"{text!r} is not {n} numbers") from None
    if len(values) != n:
        raise InputError(path, where, f"{text!r} is not {n} numbers")
    if not np.isfinite(values).all():
        raise InputError(path, where, f"{text!r} is not finite")
    return values


def _cable_set(root, path, cable_set: str | None):
    if root.tag != "cables":
        raise InputError(path, f"<{root.tag}>", "not a CASPR cables file (its root element is not <cables>)")
    sets = root.findall("cable_set")
    wanted = cable_set or root.get("default_cable_set")
    if wanted is None:
        if len(sets) != 1:
            raise InputError(path, "<cables>", "no default_cable_set: name one with --cable-set")
        return sets[0]
    for s in sets:
        if s.get("id") == wanted:
            return s
    ids = ", ".join(repr(s.get("id")) for s in sets) or "none"
    raise InputError(path, "<cables>", f"no cable_set with id {wanted!r} (the file has {ids})")


def _cable(element, path, set_id: str, body: CasprBody | None) -> CasprCable:
    name = element.get("name") or "?"
    where = f"cable_set {set_id!r}, {element.tag} {name!r}"
    if element.tag != "cable_ideal":
        raise InputError(
            path,
            where,
            f"<{element.tag}> is not supported: only <cable_ideal> cables (a straight, "
            "inextensible cable between the frame and the platform) map onto the robot file",
        )
    reference = element.get("attachment_reference", "joint")
    if reference not in ("joint", "com"):
        raise InputError(
            path, where, f"attachment_reference={reference!r}: only 'joint' and 'com' exist in CASPR"
        )
    if reference == "com" and body is None:
        raise InputError(
            path,
            where,
            "attachment_reference='com' locates the platform end from the centre of mass: "
            "give the bodies file (--bodies) that holds <com_location>",
        )
    props = element.find("properties")
    if props is None:
        raise InputError(path, where, "no <properties>")
    f_min = _numbers(
        _text(props, "force_min", path, f"{where}, <properties>"), 1, path, f"{where}, <force_min>"
    )[0]
    f_max = _numbers(
        _text(props, "force_max", path, f"{where}, <properties>"), 1, path, f"{where}, <force_max>"
    )[0]
    holder = element.find("attachments")
    items = list(holder) if holder is not None else []
    if len(items) != 2:
        raise InputError(
            path,
            f"{where}, <attachments>",
            f"{len(items)} attachments: the robot file holds a cable from the "
            "frame (link 0) to the platform (link 1), exactly two",
        )
    first, second = items
    radius = axis = None
    if first.tag == "base_rotating_pulley":
        w = f"{where}, <base_rotating_pulley>"
        anchor = _numbers(_text(first, "fixed_location", path, w), 3, path, f"{w}, <fixed_location>")
        radius = float(_numbers(_text(first, "pulley_radius", path, w), 1, path, f"{w}, <pulley_radius>")[0])
        if radius <= 0:
            raise InputError(path, f"{w}, <pulley_radius>", f"{radius!r} must be positive")
        axis = _numbers(_text(first, "cable_entry_vector", path, w), 3, path, f"{w}, <cable_entry_vector>")
        if np.linalg.norm(axis) < 1e-12:
            raise InputError(path, f"{w}, <cable_entry_vector>", "a zero vector has no direction")
        axis = axis / np.linalg.norm(axis)
    elif first.tag == "attachment":
        anchor = _attachment(first, 0, path, f"{where}, first <attachment>")
    else:
        raise InputError(
            path,
            f"{where}, <{first.tag}>",
            f"<{first.tag}> is not supported: the frame end is an "
            "<attachment> on link 0 or a <base_rotating_pulley>",
        )
    if second.tag != "attachment":
        raise InputError(
            path, f"{where}, <{second.tag}>", "the platform end must be an <attachment> on link 1"
        )
    attachment = _attachment(second, 1, path, f"{where}, second <attachment>")
    if reference == "com":
        attachment = attachment + body.com
    return CasprCable(name, anchor, attachment, float(f_min), float(f_max), radius, axis)


def _attachment(element, link: int, path, where: str) -> np.ndarray:
    found = _numbers(_text(element, "link", path, where), 1, path, f"{where}, <link>")[0]
    if found != link:
        raise InputError(
            path,
            f"{where}, <link>",
            f"link {found:g}: only cables from the frame (link 0) to the platform (link 1) are supported",
        )
    return _numbers(_text(element, "location", path, where), 3, path, f"{where}, <location>")


def read_bodies(path) -> CasprBody:
    """The platform of a CASPR bodies file (one moving rigid link on a SPATIAL_EULER_XYZ joint)."""
    root = _parse(path)
    if root.tag != "bodies_system":
        raise InputError(
            path, f"<{root.tag}>", "not a CASPR bodies file (its root element is not <bodies_system>)"
        )
    links = root.find("links")
    moving = [e for e in (links if links is not None else []) if e.tag.startswith("link")]
    if len(moving) != 1:
        names = ", ".join(repr(e.get("name")) for e in moving)
        raise InputError(
            path,
            "<links>",
            f"{len(moving)} moving links ({names or 'none'}): the robot file holds one "
            "platform, a multi-link robot cannot be represented",
        )
    link = moving[0]
    name = link.get("name") or "platform"
    where = f"{link.tag} {name!r}"
    if link.tag != "link_rigid":
        raise InputError(path, where, f"<{link.tag}> is not supported: the platform is a <link_rigid>")
    parent = link.find("parent")
    if parent is not None and parent.find("num") is not None:
        num = _numbers(
            _text(parent, "num", path, f"{where}, <parent>"), 1, path, f"{where}, <parent>, <num>"
        )[0]
        if num != 0:
            raise InputError(
                path,
                f"{where}, <parent>",
                f"parent link {num:g}: the platform must hang from the frame (link 0)",
            )
    joint = link.find("joint")
    if joint is None:
        raise InputError(path, where, "no <joint>")
    if joint.get("type") != JOINT_TYPE:
        raise InputError(
            path,
            f"{where}, <joint>",
            f"type={joint.get('type')!r}: only {JOINT_TYPE} (a free 6-DOF platform, "
            "position then XYZ Euler angles) is supported",
        )
    q = {
        k: _numbers(joint.get(k), 6, path, f"{where}, <joint> {k}") if joint.get(k) is not None else None
        for k in ("q_initial", "q_min", "q_max")
    }
    if (q["q_min"] is None) != (q["q_max"] is None):
        raise InputError(path, f"{where}, <joint>", "give both q_min and q_max, or neither")
    if q["q_min"] is not None and (q["q_max"] < q["q_min"]).any():
        raise InputError(path, f"{where}, <joint>", "q_max is below q_min")
    physical = link.find("physical")
    if physical is None:
        raise InputError(path, where, "no <physical>")
    mass = float(
        _numbers(_text(physical, "mass", path, f"{where}, <physical>"), 1, path, f"{where}, <mass>")[0]
    )
    if mass < 0:
        raise InputError(path, f"{where}, <mass>", f"{mass!r} must not be negative")
    com_el = physical.find("com_location")
    com = (
        _numbers(com_el.text or "", 3, path, f"{where}, <com_location>")
        if com_el is not None
        else np.zeros(3)
    )
    return CasprBody(name, mass, com, q["q_initial"], q["q_min"], q["q_max"])


def read_model(cables_path, bodies_path=None, cable_set: str | None = None) -> CasprModel:
    """A CASPR cables file (and bodies file) as a CasprModel; InputError naming the element otherwise."""
    body = read_bodies(bodies_path) if bodies_path is not None else None
    root = _parse(cables_path)
    chosen = _cable_set(root, cables_path, cable_set)
    set_id = chosen.get("id") or "?"
    cables = [_cable(e, cables_path, set_id, body) for e in chosen]
    if len(cables) < 6:
        raise InputError(
            cables_path, f"cable_set {set_id!r}", f"{len(cables)} cables: a 6-DOF platform needs at least 6"
        )
    return CasprModel(
        body.name if body else Path(str(cables_path)).stem.removesuffix("_cables"), set_id, cables, body
    )


# ---------------------------------------------------------------- the robot file


def _toml_value(value) -> str:
    """A TOML literal that reads back to the same float (repr is exact)."""
    if isinstance(value, str):
        import json

        return json.dumps(value)
    if np.ndim(value):
        return "[" + ", ".join(_toml_value(float(v)) for v in value) + "]"
    return repr(float(value))


def robot_toml(model: CasprModel, source: str = "") -> str:
    """The robot file (docs/robot.md) of a CASPR model, with every default the user must check marked."""
    cables = model.cables
    f_min = max(c.force_min for c in cables)
    f_max = min(c.force_max for c in cables)
    if f_max <= f_min:
        raise InputError(
            source or "cables",
            f"cable_set {model.cable_set!r}",
            f"no tension range is admissible for every cable (largest force_min {f_min:g} N ≥ smallest"
            f" force_max {f_max:g} N)",
        )
    lines = [
        (
            f"# Imported from CASPR{': ' + source if source else ''} (cable set {model.cable_set!r}) by"
            " factorgraph-cal import-caspr."
        ),
        "# Lines marked 'set this' are defaults: replace them with your robot's values.",
        f"name = {_toml_value(model.name)}",
    ]
    if model.body is not None and model.body.mass > 0:
        lines.append(f"platform_mass = {_toml_value(model.body.mass)}")
    uniform = len({c.force_min for c in cables}) == 1 and len({c.force_max for c in cables}) == 1
    note = "" if uniform else "  # the cables' limits differ: the range admissible for all of them"
    lines += [f"tension_min = {_toml_value(f_min)}{note}", f"tension_max = {_toml_value(f_max)}{note}"]
    body = model.body
    if body is not None and body.q_initial is not None:
        rest = body.q_initial[3:]
        comment = (
            ""
            if not np.any(rest)
            else f"  # q_initial's rotation {rest.tolist()} rad (XYZ Euler) is not kept"
        )
        lines.append(f"home = {_toml_value(body.q_initial[:3])}{comment}")
    if body is not None and body.com.any():
        lines.append(
            f"# CASPR com_location {body.com.tolist()} m: the platform weight is applied at the platform"
            " origin here"
        )
    if body is not None and body.q_min is not None:
        rotation = float(np.degrees(np.max(np.abs(np.concatenate([body.q_min[3:], body.q_max[3:]])))))
        lines += [
            "",
            "[workspace]  # from the joint's q_min / q_max",
            f"min = {_toml_value(body.q_min[:3])}",
            f"max = {_toml_value(body.q_max[:3])}",
            f"rotation_deg = {_toml_value(rotation)}",
        ]
    anchor_of, attachment_of = shared_points(model)
    for i, c in enumerate(cables):
        lines += [
            "",
            f"[[cables]]  # CASPR {c.name!r}",
            f"anchor = {_toml_value(c.anchor)}",
            f"attachment = {_toml_value(c.attachment)}",
            "offset = 0.0  # set this: CASPR has no cable length offset",
        ]
        for key, of in (("anchor_of", anchor_of), ("attachment_of", attachment_of)):
            if of[i] != i:
                lines.append(
                    f"{key} = {of[i] + 1}  # the same point as cable {of[i] + 1}'s: one point, calibrated"
                    " once"
                )
        if c.pulley_radius is not None:
            lines += [
                f"pulley_radius = {_toml_value(c.pulley_radius)}",
                f"pulley_axis = {_toml_value(c.pulley_axis)}",
            ]
    lines += ["", "[uncertainty]  # one standard deviation each: set this"]
    for key, (value, why) in IMPORT_UNCERTAINTY.items():
        lines.append(f"{key} = {_toml_value(value)}  # set this ({why})")
    if any(c.pulley_radius is not None for c in cables):
        value, why = PULLEY_RADIUS_UNCERTAINTY
        lines.append(f"pulley_radius = {_toml_value(value)}  # set this ({why})")
    return "\n".join(lines) + "\n"


def shared_points(model: CasprModel) -> tuple[np.ndarray, np.ndarray]:
    """(anchor_of, attachment_of): per cable the first cable (0-based) whose anchor (attachment) coincides
    with its own to the robot file's SHARED_TOLERANCE, its own index where none does: cables from one
    point (an octahedral crane such as NIST's RoboCrane) share one variable. Anchors over a pulley
    are not shared (each pulley has its own entry point)."""
    from .io import SHARED_TOLERANCE

    cables = model.cables
    out = []
    for field in ("anchor", "attachment"):
        of = np.arange(len(cables))
        for i, c in enumerate(cables):
            if field == "anchor" and c.pulley_radius is not None:
                continue
            for j in range(i):
                if (
                    of[j] == j
                    and not (field == "anchor" and cables[j].pulley_radius is not None)
                    and np.linalg.norm(getattr(c, field) - getattr(cables[j], field)) < SHARED_TOLERANCE
                ):
                    of[i] = j
                    break
        out.append(of)
    return out[0], out[1]


def shared_messages(model: CasprModel) -> list[str]:
    """One line per shared point of the imported model: 'cables 5 and 6 share one anchor: …'."""
    lines = []
    for field, of in zip(("anchor", "attachment"), shared_points(model)):
        for j in np.flatnonzero(of == np.arange(len(of))):
            group = np.flatnonzero(of == j)
            if len(group) > 1:
                names = ", ".join(str(i + 1) for i in group[:-1]) + f" and {group[-1] + 1}"
                lines.append(
                    f"cables {names} share one {field} (the same point in the CASPR model): "
                    f"one variable, {field}_of = {j + 1} in the robot file"
                )
    return lines


def import_caspr(
    cables_path, out, bodies_path=None, cable_set: str | None = None, messages: list | None = None
) -> Path:
    """Read a CASPR model and write its robot file to ``out`` (atomically); returns the path.
    The written file is read back as a robot before it is kept, so what is written is valid.
    ``messages``: a list the lines of shared_messages are appended to (points the model's cables share)."""
    from .io import robot_from_toml

    model = read_model(cables_path, bodies_path, cable_set)
    text = robot_toml(model, str(cables_path))
    robot_from_toml(text, out)
    if messages is not None:
        messages.extend(shared_messages(model))
    return atomic_write(out, text)


# ---------------------------------------------------------------- writing


def _xml_numbers(values) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))


def _rotation_bound(robot) -> float | None:
    workspace = getattr(robot, "workspace", None)
    return (
        None if workspace is None or workspace.rotation_deg is None else math.radians(workspace.rotation_deg)
    )


def cables_xml(robot) -> str:
    """The CASPR cables file of ``robot`` (cable set ``calibrated``)."""
    from xml.sax.saxutils import quoteattr

    radii = getattr(robot, "pulley_radius", None)
    axes = getattr(robot, "pulley_axis", None)
    out = [
        '<?xml version="1.0" encoding="utf-8"?>',
        (
            "<!-- Written by factorgraph-cal export-caspr. CASPR has no cable length offset: each cable's"
            " identified"
        ),
        "     offset (L = rho + offset) is given in a comment; the robot file keeps it. -->",
        f'<cables default_cable_set="{CALIBRATED_SET}">',
        f'  <cable_set id="{CALIBRATED_SET}">',
    ]
    for i in range(robot.m):
        out += [
            f"    <!-- offset {float(robot.offsets[i])!r} m -->",
            f'    <cable_ideal name={quoteattr(f"cable {i + 1}")} attachment_reference="joint">',
            "      <properties>",
            f"        <force_min>{float(robot.tension_min)!r}</force_min>",
            f"        <force_max>{float(robot.tension_max)!r}</force_max>",
            "      </properties>",
            "      <attachments>",
        ]
        if radii is not None and radii[i] > 0:
            out += [
                "        <base_rotating_pulley>",
                f"          <fixed_location>{_xml_numbers(robot.anchors[i])}</fixed_location>",
                f"          <pulley_radius>{float(radii[i])!r}</pulley_radius>",
                f"          <cable_entry_vector>{_xml_numbers(axes[i])}</cable_entry_vector>",
                "        </base_rotating_pulley>",
            ]
        else:
            out += [
                "        <attachment>",
                "          <link>0</link>",
                f"          <location>{_xml_numbers(robot.anchors[i])}</location>",
                "        </attachment>",
            ]
        out += [
            "        <attachment>",
            "          <link>1</link>",
            f"          <location>{_xml_numbers(robot.attachments[i])}</location>",
            "        </attachment>",
            "      </attachments>",
            "    </cable_ideal>",
        ]
    out += ["  </cable_set>", "</cables>"]
    return "\n".join(out) + "\n"


def bodies_xml(robot) -> str:
    """The CASPR bodies file of ``robot``: one rigid platform on a SPATIAL_EULER_XYZ joint."""
    from xml.sax.saxutils import quoteattr

    home = getattr(robot, "home", None)
    home = robot.home_position() if home is None else np.asarray(home)
    attrs = f'type="{JOINT_TYPE}" q_initial="{_xml_numbers(np.concatenate([home, np.zeros(3)]))}"'
    workspace = getattr(robot, "workspace", None)
    if workspace is not None:
        angle = _rotation_bound(robot) or 0.0
        attrs += (
            f' q_min="{_xml_numbers(np.concatenate([workspace.min, -np.full(3, angle)]))}"'
            f' q_max="{_xml_numbers(np.concatenate([workspace.max, np.full(3, angle)]))}"'
        )
    lo, hi = robot.anchors.min(axis=0), robot.anchors.max(axis=0)
    display = " ".join(f"{v:g}" for pair in zip(lo, hi) for v in pair)
    mass = robot.platform_mass or 0.0
    return (
        "\n".join(
            [
                '<?xml version="1.0" encoding="utf-8"?>',
                (
                    "<!-- Written by factorgraph-cal export-caspr. "
                    "The inertia is not identified by calibration: set it. -->"
                ),
                "<bodies_system>",
                f'  <links display_range="{display}" view_angle="-37 32">',
                f'    <link_rigid num="1" name={quoteattr(robot.name)}>',
                f"      <joint {attrs}/>",
                "      <physical>",
                f"        <mass>{float(mass)!r}</mass>"
                + ("  <!-- no platform_mass in the robot file -->" if not robot.platform_mass else ""),
                "        <com_location>0.0 0.0 0.0</com_location>",
                "        <end_location>0.0 0.0 0.0</end_location>",
                '        <inertia ref="com">',
                *[f"          <{k}>0.0</{k}>" for k in ("Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz")],
                "        </inertia>",
                "      </physical>",
                "      <parent>",
                "        <num>0</num>",
                "        <location>0.0 0.0 0.0</location>",
                "      </parent>",
                "    </link_rigid>",
                "  </links>",
                "</bodies_system>",
            ]
        )
        + "\n"
    )


def export_caspr(robot, out_dir) -> tuple[Path, Path]:
    """Write ``robot`` as CASPR files DIR/<name>_cables.xml and DIR/<name>_bodies.xml (atomically)."""
    stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in robot.name) or "robot"
    out_dir = Path(out_dir)
    return (
        atomic_write(out_dir / f"{stem}_cables.xml", cables_xml(robot)),
        atomic_write(out_dir / f"{stem}_bodies.xml", bodies_xml(robot)),
    )
