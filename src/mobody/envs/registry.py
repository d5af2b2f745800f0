"""The task registry: every ODRL locomotion task, its shifted model, and its env factory.

A task is `<robot>-<shift>-<level>` (gravity, friction) or `<robot>-<shift>-<variant>-<level>`
(kinematic, morph). Its *source* domain is the unchanged robot, its *target* domain the
shifted one. Each task is also registered with Gymnasium as `mobody/<task>`.

Adroit tasks are `<pen|door>-<broken-joint|shrink-finger>-<level>` (ODRL's names); their shift
is `kinematic` / `morph` with the variant `broken-joint` / `shrink-finger`.

The registry is open: `register_task` adds tasks of new robots.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import hashlib
import os
import stat
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable

import gymnasium
import mujoco

from mobody.envs import shifts
from mobody.envs.robots import ADROIT_ROBOTS, LOCOMOTION_ROBOTS, ROBOTS, Robot
from mobody.envs.scores import reference_returns
from mobody.errors import MobodyError, UnknownTaskError

DOMAINS = ("target", "source")
GYM_NAMESPACE = "mobody"


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    robot: str
    shift: str
    """gravity, friction, kinematic or morph."""
    variant: str | None
    """Which part a kinematic/morph shift changes (e.g. footjnt); None for gravity/friction."""
    level: str
    """0.1/0.5/2.0/5.0 for gravity/friction, easy/medium/hard otherwise."""
    description: str
    """What changes, in words."""
    edits: Callable[[ET.Element], list[shifts.Edit]] = dataclasses.field(repr=False)
    """The base-XML edits that make the target robot."""
    note: str = ""

    @property
    def ref_random(self) -> float:
        return reference_returns(self.robot, self.shift, self.level)[0]

    @property
    def ref_expert(self) -> float:
        return reference_returns(self.robot, self.shift, self.level)[1]

    @property
    def robot_spec(self) -> Robot:
        return ROBOTS[self.robot]

    @property
    def shift_name(self) -> str:
        """The shift column of ODRL's tables: e.g. `kinematic-footjnt`, `gravity`."""
        return self.shift if self.variant is None else f"{self.shift}-{self.variant}"


_TASKS: dict[str, Task] = {}


def register_task(task: Task) -> None:
    """Add a task to the registry and to Gymnasium (as `mobody/<name>`)."""
    if task.name in _TASKS:
        raise ValueError(f"task {task.name!r} is already registered")
    _TASKS[task.name] = task
    gymnasium.register(
        id=f"{GYM_NAMESPACE}/{task.name}",
        # a string and plain kwargs: the spec serialises (`env.spec.to_json()`, pickling, Minari)
        entry_point=f"{__name__}:gym_entry_point",
        kwargs={"task": task.name},
        max_episode_steps=task.robot_spec.episode_steps,
    )


def tasks() -> list[str]:
    """Names of all registered tasks, in registry order."""
    return list(_TASKS)


def robot_names() -> list[str]:
    return list(ROBOTS)


def canonical_name(name: str) -> str:
    """Accept ODRL spellings too: `Walker2d_friction_0.5` -> `walker2d-friction-0.5`."""
    return name.strip().lower().replace("_", "-")


def get_task(name: str) -> Task:
    """The registered task of that name, or an error suggesting the closest names."""
    key = canonical_name(name)
    if key in _TASKS:
        return _TASKS[key]
    close = difflib.get_close_matches(key, list(_TASKS), n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise UnknownTaskError(f"unknown task {name!r}{hint} (`mobody envs list` shows all {len(_TASKS)})")


# --- models ---


def model_xml(name: str, domain: str = "target") -> str:
    """The MJCF of a task's target robot (Gymnasium's base file plus the shift's edits) or
    source robot (the base file unedited), both free of deprecated MuJoCo attributes."""
    task = get_task(name)
    root = task.robot_spec.base_root()
    if _check_domain(domain) == "target":
        shifts.apply_edits(root, task.edits(root))
    _replace_settotalmass(root)
    return ET.tostring(root, encoding="unicode")


def _replace_settotalmass(root: ET.Element) -> None:
    """Turn `settotalmass` (HalfCheetah) into the equivalent geom density.

    MuJoCo >= 3.3 deprecates `settotalmass` and logs a warning to MUJOCO_LOG.TXT in the
    working directory on every compile. Scaling the density scales every mass and inertia by
    the same factor, so the compiled model is the same (to rounding), shifted or not.
    """
    compiler = root.find("compiler")
    total = None if compiler is None else compiler.attrib.pop("settotalmass", None)
    if total is None:
        return
    if any(g.get("density") or g.get("mass") for g in root.find("worldbody").iter("geom")):
        raise NotImplementedError("settotalmass with per-geom density or mass")
    unscaled = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    default_geom = root.find("./default/geom")
    density = float(default_geom.get("density", 1000.0)) * float(total) / float(unscaled.body_mass.sum())
    default_geom.set("density", repr(density))


def compiled_model(name: str, domain: str = "target") -> mujoco.MjModel:
    """The compiled MuJoCo model of a task's source or target robot."""
    return mujoco.MjModel.from_xml_string(model_xml(name, domain))


def private_dir() -> str:
    """The per-user directory of the generated MJCF files: `$XDG_CACHE_HOME/mobody-xml` (default
    `~/.cache/mobody-xml`), made with mode 0700 and checked to be a real directory of this user
    that no one else may write (else a one-line error); never a shared fixed path of the system's
    temporary folder, where another user could plant a model first."""
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    directory = os.path.join(cache, "mobody-xml")
    try:
        os.makedirs(directory, mode=0o700, exist_ok=True)
    except OSError:  # a home that cannot be written: a fresh private directory of this process
        return _process_dir()
    info = os.lstat(directory)
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid():
        raise MobodyError(f"{directory} is not a directory of this user; mobody keeps models only in its own")
    if info.st_mode & 0o077:
        os.chmod(directory, 0o700)  # ours: made private before any model is read from it
    return directory


@functools.cache
def _process_dir() -> str:
    return tempfile.mkdtemp(prefix="mobody-xml-")  # mode 0700, a name no one can choose first


def xml_path(name: str, domain: str = "target") -> str:
    """A file holding the task's MJCF (what the env loads), in `private_dir()`; content-addressed
    and checked by content before use: a file there that does not hold the model is written again
    (atomically)."""
    task = get_task(name)
    text = model_xml(name, domain)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    directory = private_dir()
    stem = task.name if domain == "target" else f"{task.robot}-source"
    path = os.path.join(directory, f"{stem}-{digest}.xml")
    if _content(path) != text:
        fd, tmp = tempfile.mkstemp(dir=directory, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)  # atomic: concurrent builders never see a partial file
    return path


def _content(path: str) -> str | None:
    """The text of the regular file `path` (never through a symlink), or None."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            return None
        try:
            return f.read().decode()
        except UnicodeDecodeError:
            return None


def _check_domain(domain: str) -> str:
    if domain not in DOMAINS:
        raise MobodyError(f"domain must be 'target' or 'source', not {domain!r}")
    return domain


# --- envs ---


def gym_entry_point(task: str, domain: str = "target", **kwargs) -> gymnasium.Env:
    """What `gymnasium.make("mobody/<task>")` calls (named in the registered spec as a string)."""
    spec = get_task(task)
    return spec.robot_spec.env_class(xml_file=xml_path(task, domain), **kwargs)


def make(task: str, domain: str = "target", **kwargs) -> gymnasium.Env:
    """A Gymnasium env of the task's target (shifted) or source (unchanged) robot.

    1,000-step episodes (Adroit: 200). Options: `healthy_reward="v3"|"v5"` (default v3, as ODRL),
    `ant_obs_dim=27|111` (Ant only; 111 pads ODRL's zero contact dims), and any keyword of
    the Gymnasium v5 env (e.g. `render_mode`, `reset_noise_scale`).
    """
    spec = get_task(task)
    _check_domain(domain)
    if "ant_obs_dim" in kwargs and spec.robot != "ant":
        raise MobodyError(f"ant_obs_dim applies to ant tasks only, not {spec.name!r}")
    return gymnasium.make(f"{GYM_NAMESPACE}/{spec.name}", domain=domain, **kwargs)


# --- the 80 ODRL locomotion tasks ---

_LEVEL_FACTOR = {"easy": "x0.8", "medium": "x0.5", "hard": "x0.2"}


def _register_locomotion_tasks() -> None:
    for robot in LOCOMOTION_ROBOTS:
        for level in shifts.GRAVITY_LEVELS:
            register_task(
                Task(
                    name=f"{robot}-gravity-{level}",
                    robot=robot,
                    shift="gravity",
                    variant=None,
                    level=level,
                    description=f"gravity x{level} (z = {shifts.GRAVITY_Z[level]})",
                    edits=lambda root, level=level: shifts.gravity_edits(level),
                )
            )
        for level in shifts.FRICTION_LEVELS:
            where = "robot geoms; floor keeps 1.0" if robot == "hopper" else "all geoms"
            note = ""
            if robot == "hopper" and level in ("0.1", "0.5"):
                note = (
                    "hopper friction 0.1 and 0.5 are the same dynamics: MuJoCo takes the max of"
                    " the two frictions and the floor's 1.0 dominates"
                )
            register_task(
                Task(
                    name=f"{robot}-friction-{level}",
                    robot=robot,
                    shift="friction",
                    variant=None,
                    level=level,
                    description=f"friction x{level} ({where})",
                    edits=lambda root, level=level: shifts.friction_edits(root, level),
                    note=note,
                )
            )
        for variant in shifts.KINEMATIC_RANGES[robot]:
            for level in shifts.DIFFICULTY_LEVELS:
                span = "span" if robot == "ant" and variant == "anklejnt" else "range"
                register_task(
                    Task(
                        name=f"{robot}-kinematic-{variant}-{level}",
                        robot=robot,
                        shift="kinematic",
                        variant=variant,
                        level=level,
                        description=f"{shifts.KINEMATIC_DESCRIPTIONS[robot, variant]},"
                        f" {span} {_LEVEL_FACTOR[level]}",
                        edits=lambda root, r=robot, v=variant, lv=level: shifts.kinematic_edits(r, v, lv),
                    )
                )
        for variant in shifts.MORPH_ROWS[robot]:
            for level in shifts.DIFFICULTY_LEVELS:
                register_task(
                    Task(
                        name=f"{robot}-morph-{variant}-{level}",
                        robot=robot,
                        shift="morph",
                        variant=variant,
                        level=level,
                        description=shifts.MORPH_DESCRIPTIONS[robot, variant],
                        edits=lambda root, r=robot, v=variant, lv=level: shifts.morph_edits(r, v, lv),
                    )
                )


_register_locomotion_tasks()


# --- the 12 ODRL Adroit tasks ---

ADROIT_SHIFTS = {
    "broken-joint": ("kinematic", shifts.broken_joint_edits),
    "shrink-finger": ("morph", shifts.shrink_finger_edits),
}


def _register_adroit_tasks() -> None:
    for robot in ADROIT_ROBOTS:
        for variant, (shift, edits) in ADROIT_SHIFTS.items():
            for level in shifts.DIFFICULTY_LEVELS:
                note = ""
                if variant == "shrink-finger" and level == "hard":
                    note = (
                        "ODRL's hard little finger keeps its distal segment 0.03125 beyond the middle one"
                        " (the pattern gives 0.003125); kept for parity"
                    )
                register_task(
                    Task(
                        name=f"{robot}-{variant}-{level}",
                        robot=robot,
                        shift=shift,
                        variant=variant,
                        level=level,
                        description=f"{shifts.ADROIT_DESCRIPTIONS[variant]},"
                        f" x{shifts.ADROIT_LEVEL_FACTOR[level]}",
                        edits=lambda root, e=edits, lv=level: e(root, lv),
                        note=note,
                    )
                )


_register_adroit_tasks()
