"""The ODRL dynamics shifts, as edits of Gymnasium's own base MJCF files.

Every value below is taken from the ODRL XML files (spec `odrl-envs.md` §1), written in the
units and local coordinates of the Gymnasium base file it edits (radians for HalfCheetah,
degrees for the others). Hopper and Walker2d use the local-coordinate equivalents of §1.6,
because ODRL's global-coordinate files no longer load in MuJoCo >= 2.3.

A shift is a list of `Edit`s applied to the parsed base XML; nothing is copied from other
projects' XML files.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET

GRAVITY_LEVELS = ("0.1", "0.5", "2.0", "5.0")
FRICTION_LEVELS = ("0.1", "0.5", "2.0", "5.0")
DIFFICULTY_LEVELS = ("easy", "medium", "hard")

# gravity z for each level; ODRL writes these rounded values, not -9.81 * factor.
GRAVITY_Z = {"0.1": -0.981, "0.5": -4.905, "2.0": -19.62, "5.0": -49.05}


@dataclasses.dataclass(frozen=True)
class Edit:
    """Set (or, with value None, remove) one attribute of the named element."""

    tag: str
    name: str | None
    attribute: str
    value: str | None


def _find(root: ET.Element, tag: str, name: str | None) -> ET.Element:
    # no name: the first element of that tag (e.g. <option>)
    path = f".//{tag}" if name is None else f".//{tag}[@name='{name}']"
    found = root.find(path)
    if found is None:
        raise LookupError(f"base model has no <{tag} name={name!r}>")
    return found


def apply_edits(root: ET.Element, edits: list[Edit]) -> None:
    for edit in edits:
        element = _find(root, edit.tag, edit.name)
        if edit.value is None:
            element.attrib.pop(edit.attribute, None)
        else:
            element.set(edit.attribute, edit.value)


def _number(x: float) -> str:
    return repr(round(x, 10))


def gravity_edits(level: str) -> list[Edit]:
    return [Edit("option", None, "gravity", f"0 0 {_number(GRAVITY_Z[level])}")]


def friction_edits(root: ET.Element, level: str) -> list[Edit]:
    """Scale every friction attribute the base file writes (the default class and per-geom).

    Elements that write no friction (the Hopper floor) keep MuJoCo's built-in `1 0.005
    0.0001`, exactly as in ODRL; that is why hopper friction 0.1 and 0.5 are the same task.
    """
    factor = float(level)

    def scaled(element: ET.Element) -> str:
        return " ".join(_number(float(v) * factor) for v in element.attrib["friction"].split())

    edits = [
        Edit("default/geom", None, "friction", scaled(geom))
        for geom in root.findall("./default/geom")
        if "friction" in geom.attrib
    ]
    for geom in root.find("worldbody").iter("geom"):
        if "friction" in geom.attrib:
            edits.append(Edit("geom", geom.attrib["name"], "friction", scaled(geom)))
    return edits


# --- kinematic shifts: joint ranges (easy, medium, hard), in the base file's angle unit ---

KINEMATIC_RANGES: dict[str, dict[str, dict[str, tuple[tuple[float, float], ...]]]] = {
    "halfcheetah": {
        "footjnt": {
            "bfoot": ((-0.32, 0.628), (-0.2, 0.3925), (-0.08, 0.157)),
            "ffoot": ((-0.4, 0.4), (-0.25, 0.25), (-0.1, 0.1)),
        },
        "thighjnt": {
            "bthigh": ((-0.416, 0.84), (-0.26, 0.525), (-0.104, 0.21)),
            "fthigh": ((-0.8, 0.56), (-0.5, 0.35), (-0.2, 0.14)),
        },
    },
    "hopper": {
        "footjnt": {"foot_joint": ((-36, 36), (-22.5, 22.5), (-9, 9))},
        "legjnt": {"leg_joint": ((-120, 0), (-75, 0), (-30, 0))},
    },
    "walker2d": {
        "footjnt": {
            "foot_joint": ((-36, 36), (-22.5, 22.5), (-9, 9)),
            "foot_left_joint": ((-36, 36), (-22.5, 22.5), (-9, 9)),
        },
        "thighjnt": {
            "thigh_joint": ((-120, 0), (-75, 0), (-30, 0)),
            "thigh_left_joint": ((-120, 0), (-75, 0), (-30, 0)),
        },
    },
    "ant": {
        # narrowed from the 70-degree end; the 30-degree end stays
        "anklejnt": {
            "ankle_1": ((30, 62), (30, 50), (30, 38)),
            "ankle_2": ((-62, -30), (-50, -30), (-38, -30)),
            "ankle_3": ((-62, -30), (-50, -30), (-38, -30)),
            "ankle_4": ((30, 62), (30, 50), (30, 38)),
        },
        "hipjnt": {f"hip_{i}": ((-24, 24), (-15, 15), (-6, 6)) for i in range(1, 5)},
    },
}


def kinematic_edits(robot: str, variant: str, level: str) -> list[Edit]:
    index = DIFFICULTY_LEVELS.index(level)
    return [
        Edit("joint", joint, "range", f"{_number(lo)} {_number(hi)}")
        for joint, levels in KINEMATIC_RANGES[robot][variant].items()
        for lo, hi in [levels[index]]
    ]


# --- morphology shifts: (tag, name, attribute) -> value per level (easy, medium, hard) ---


def _same(value: str | None) -> tuple[str | None, str | None, str | None]:
    return (value, value, value)


def _cheetah_thigh_rows():
    # ODRL re-specifies thighs and shins as fromto capsules; the shins are identical at every
    # level (so they shorten too), the thighs depend on the level.
    bthigh_x = ("0.11", "0.08", "0.02")
    fthigh_ab = (("-.09", "-.1"), ("-.07", "-.08"), ("-.04", "-.05"))
    rows = []
    for name in ("bthigh", "bshin", "fthigh", "fshin"):
        rows += [("geom", name, "axisangle", _same(None)), ("geom", name, "pos", _same(None))]
        rows.append(("geom", name, "size", _same(".046")))
    rows += [
        ("geom", "bthigh", "fromto", tuple(f"0 0 0 {x} 0 -{x}" for x in bthigh_x)),
        ("body", "bshin", "pos", tuple(f"{x} 0 -{x}" for x in bthigh_x)),
        ("geom", "bshin", "fromto", _same("0 0 0 -.13 0 -.15")),
        ("body", "bfoot", "pos", _same("-.13 0 -.15")),
        ("geom", "fthigh", "fromto", tuple(f"0 0 0 {a} 0 {b}" for a, b in fthigh_ab)),
        ("body", "fshin", "pos", tuple(f"{a} 0 {b}" for a, b in fthigh_ab)),
        ("geom", "fshin", "fromto", _same("0 0 0 .11 0 -.13")),
        ("body", "ffoot", "pos", _same(".11 0 -.13")),
    ]
    return tuple(rows)


# Hopper/Walker2d torso: the torso grows upward from its fixed bottom end.
_TORSO_GROWTH = (
    ("geom", "torso_geom", "pos", ("0 0 0.04", "0 0 0.12", "0 0 0.2")),
    ("geom", "torso_geom", "size", ("0.075 0.24", "0.1 0.32", "0.125 0.4")),
)


def _walker_leg_rows():
    # the knee moves down, total leg length unchanged: longer thigh, shorter shin
    rows = []
    for side in ("", "_left"):
        rows += [
            ("geom", f"thigh{side}_geom", "pos", ("0 0 -0.275", "0 0 -0.35", "0 0 -0.425")),
            ("geom", f"thigh{side}_geom", "size", ("0.05 0.275", "0.05 0.35", "0.05 0.425")),
            ("geom", f"leg{side}_geom", "pos", ("0 0 -0.05", "0 0 -0.125", "0 0 -0.2")),
            ("geom", f"leg{side}_geom", "size", ("0.04 0.2", "0.04 0.125", "0.04 0.05")),
            ("joint", f"leg{side}_joint", "pos", ("0 0 0.15", "0 0 0", "0 0 -0.15")),
        ]
    return tuple(rows)


def _ant_ankle_rows(geoms_and_signs):
    ends = ("0.32", "0.2", "0.08")
    return tuple(
        ("geom", geom, "fromto", tuple(f"0.0 0.0 0.0 {sx}{e} {sy}{e} 0.0" for e in ends))
        for geom, sx, sy in geoms_and_signs
    )


_FRONT_ANKLES = (("left_ankle_geom", "", ""), ("right_ankle_geom", "-", ""))
_BACK_ANKLES = (("third_ankle_geom", "-", "-"), ("fourth_ankle_geom", "", "-"))

MORPH_ROWS = {
    "halfcheetah": {
        "torso": (
            ("geom", "torso", "fromto", ("-.4 0 0 .4 0 0", "-.25 0 0 .25 0 0", "-.1 0 0 .1 0 0")),
            ("geom", "head", "pos", (".5 0 .1", ".35 0 .1", ".2 0 .1")),
            ("body", "bthigh", "pos", ("-.4 0 0", "-.25 0 0", "-.1 0 0")),
            ("body", "fthigh", "pos", (".4 0 0", ".25 0 0", ".1 0 0")),
        ),
        "thigh": _cheetah_thigh_rows(),
    },
    "hopper": {
        # factors 0.8 / 0.6 / 0.4 (not the usual 0.8 / 0.5 / 0.2)
        "foot": (
            ("geom", "foot_geom", "pos", ("-0.078 0 0.1", "-0.091 0 0.1", "-0.104 0 0.1")),
            ("geom", "foot_geom", "size", ("0.048 0.156", "0.036 0.117", "0.024 0.078")),
        ),
        "torso": _TORSO_GROWTH,
    },
    "walker2d": {"leg": _walker_leg_rows(), "torso": _TORSO_GROWTH},
    "ant": {
        "alllegs": _ant_ankle_rows(_FRONT_ANKLES + _BACK_ANKLES),
        "halflegs": _ant_ankle_rows(_FRONT_ANKLES),
    },
}


def morph_edits(robot: str, variant: str, level: str) -> list[Edit]:
    index = DIFFICULTY_LEVELS.index(level)
    return [
        Edit(tag, name, attribute, values[index])
        for tag, name, attribute, values in MORPH_ROWS[robot][variant]
    ]


KINEMATIC_DESCRIPTIONS = {
    ("halfcheetah", "footjnt"): "range of bfoot, ffoot joints",
    ("halfcheetah", "thighjnt"): "range of bthigh, fthigh joints",
    ("hopper", "footjnt"): "range of foot joint",
    ("hopper", "legjnt"): "range of leg (knee) joint",
    ("walker2d", "footjnt"): "range of both foot joints",
    ("walker2d", "thighjnt"): "range of both thigh joints",
    ("ant", "anklejnt"): "range of the 4 ankle joints (70-degree end)",
    ("ant", "hipjnt"): "range of the 4 hip joints",
}

MORPH_DESCRIPTIONS = {
    ("halfcheetah", "torso"): "shorter torso, head and hips moved in (mass 14 kept)",
    ("halfcheetah", "thigh"): "shorter thighs; shins shorter at every level",
    ("hopper", "foot"): "shorter, thinner foot (x0.8 / x0.6 / x0.4)",
    ("hopper", "torso"): "longer, thicker torso (heavier)",
    ("walker2d", "leg"): "knees lower on both legs: longer thighs, shorter shins",
    ("walker2d", "torso"): "longer, thicker torso (heavier)",
    ("ant", "alllegs"): "shorter lower legs on all 4 legs",
    ("ant", "halflegs"): "shorter lower legs on the 2 front legs",
}


# --- Adroit (pen, door): broken joints and shrunken fingers, spec `odrl-envs.md` §2 ---

ADROIT_LEVEL_FACTOR = {"easy": 0.5, "medium": 0.25, "hard": 0.125}
BROKEN_JOINTS = ("FFJ3", "FFJ2", "FFJ1", "FFJ0", "THJ4", "THJ3", "THJ2", "THJ1", "THJ0")
"""The index finger's and the thumb's joints; their ranges shrink, the actuators' ctrlrange does not."""
SHRUNK_FINGERS = ("ff", "mf", "rf", "lf")
"""First, middle, ring and little finger; the thumb keeps its size."""
SEGMENTS = ("proximal", "middle", "distal")
# ODRL's hard little finger: the distal body sits 0.03125 beyond the middle segment, where the
# pattern gives 0.003125 (a typo, kept for parity; docs/fidelity.md).
ODRL_HARD_LFDISTAL_Z = 0.03125
# ODRL writes the index finger's middle touch-site depth as .0036 / .0018 / .0009 (the pattern
# gives .0035 / ...); sites carry no physics, the values are kept only for parity.
ODRL_FFMIDDLE_TOUCH_DEPTH = {"easy": 0.0036, "medium": 0.0018, "hard": 0.0009}
UNSCALED_SITES = frozenset({"Tch_mfproximal"})
"""ODRL leaves this touch site's position unscaled at every level."""


# ODRL's broken-joint XMLs give the thumb's THJ0 the lower bound -1.57 x factor (-0.785 / -0.3925 /
# -0.19625) where its base range says -1.571; kept for parity (docs/fidelity.md).
ODRL_THJ0_LOW = {"easy": -0.785, "medium": -0.3925, "hard": -0.19625}


def broken_joint_edits(root: ET.Element, level: str) -> list[Edit]:
    factor = ADROIT_LEVEL_FACTOR[level]
    edits = []
    for joint in BROKEN_JOINTS:
        low, high = (float(v) for v in _find(root, "joint", joint).attrib["range"].split())
        low = ODRL_THJ0_LOW[level] if joint == "THJ0" else low * factor
        edits.append(Edit("joint", joint, "range", f"{_number(low)} {_number(high * factor)}"))
    return edits


def _scale_z(text: str, factor: float) -> str:
    values = [float(v) for v in text.split()]
    values[-1] *= factor
    return " ".join(_number(v) for v in values)


def shrink_finger_edits(root: ET.Element, level: str) -> list[Edit]:
    """Shorten every segment of the four fingers along its length (z): capsules' half-lengths and
    centres, the next segment's offset, inertial centres, fingertip and touch sites. Masses,
    inertias, radii and the (visual) meshes stay as they are."""
    factor = ADROIT_LEVEL_FACTOR[level]
    edits = []
    for finger in SHRUNK_FINGERS:
        if finger == "lf":  # the little finger's knuckle sits on its own metacarpal segment
            knuckle = _find(root, "body", "lfknuckle")
            edits.append(Edit("body", "lfknuckle", "pos", _scale_z(knuckle.get("pos"), factor)))
        for segment in SEGMENTS:
            name = f"{finger}{segment}"
            body = _find(root, "body", name)
            if segment != "proximal":
                edits.append(Edit("body", name, "pos", _scale_z(body.get("pos"), factor)))
            inertial = body.find("inertial")
            edits.append(
                Edit(f"body[@name='{name}']/inertial", None, "pos", _scale_z(inertial.get("pos"), factor))
            )
            capsule = _find(root, "geom", f"C_{name}")
            edits.append(Edit("geom", f"C_{name}", "size", _scale_z(capsule.get("size"), factor)))
            edits.append(Edit("geom", f"C_{name}", "pos", _scale_z(capsule.get("pos"), factor)))
            if segment == "distal" and finger in ("rf", "lf"):  # ODRL scales these two visual offsets only
                visual = _find(root, "geom", f"V_{name}")
                edits.append(Edit("geom", f"V_{name}", "pos", _scale_z(visual.get("pos"), factor)))
            for site in body.findall("site"):
                site_name = site.get("name")
                if site_name not in UNSCALED_SITES:
                    edits.append(Edit("site", site_name, "pos", _scale_z(site.get("pos"), factor)))
                if "size" in site.attrib:
                    edits.append(Edit("site", site_name, "size", _scale_z(site.get("size"), factor)))
    edits.append(
        Edit("site", "Tch_ffmiddle", "size", f"0.009 0.002 {_number(ODRL_FFMIDDLE_TOUCH_DEPTH[level])}")
    )
    if level == "hard":
        edits.append(Edit("body", "lfdistal", "pos", f"0 0 {_number(ODRL_HARD_LFDISTAL_Z)}"))
    return edits


ADROIT_DESCRIPTIONS = {
    "broken-joint": "range of the index finger's and thumb's joints",
    "shrink-finger": "shorter segments of the four fingers (thumb, masses and radii unchanged)",
}
