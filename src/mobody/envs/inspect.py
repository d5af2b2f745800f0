"""Compare compiled models and check that every task builds, steps and really shifts.

`model_diff` lists the compiled parameters of a task's target robot that differ from its
source robot. `check_tasks` builds and steps every task's env, confirms each shift changes the
compiled model, and finds tasks whose dynamics are identical (same-seed, same-action rollouts
that agree bit for bit): hopper friction 0.1 and 0.5 are, by MuJoCo's max rule for friction.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections import defaultdict
from collections.abc import Callable, Iterable

import mujoco
import numpy as np

from mobody.envs.registry import compiled_model, get_task, make

# (model field, MuJoCo object type of its rows or None for global options)
COMPARED_FIELDS: tuple[tuple[str, mujoco.mjtObj | None], ...] = (
    ("opt.gravity", None),
    ("opt.timestep", None),
    ("body_pos", mujoco.mjtObj.mjOBJ_BODY),
    ("body_quat", mujoco.mjtObj.mjOBJ_BODY),
    ("body_mass", mujoco.mjtObj.mjOBJ_BODY),
    ("body_inertia", mujoco.mjtObj.mjOBJ_BODY),
    ("body_ipos", mujoco.mjtObj.mjOBJ_BODY),
    ("geom_size", mujoco.mjtObj.mjOBJ_GEOM),
    ("geom_pos", mujoco.mjtObj.mjOBJ_GEOM),
    ("geom_quat", mujoco.mjtObj.mjOBJ_GEOM),
    ("geom_friction", mujoco.mjtObj.mjOBJ_GEOM),
    ("jnt_range", mujoco.mjtObj.mjOBJ_JOINT),
    ("jnt_pos", mujoco.mjtObj.mjOBJ_JOINT),
    ("actuator_gear", mujoco.mjtObj.mjOBJ_ACTUATOR),
    ("actuator_ctrlrange", mujoco.mjtObj.mjOBJ_ACTUATOR),
)


@dataclasses.dataclass(frozen=True)
class ParamDiff:
    field: str
    element: str
    source: np.ndarray
    target: np.ndarray


def _field(model: mujoco.MjModel, field: str) -> np.ndarray:
    obj = model
    for part in field.split("."):
        obj = getattr(obj, part)
    return np.atleast_1d(np.asarray(obj, dtype=np.float64))


def _element_name(model: mujoco.MjModel, objtype, index: int) -> str:
    if objtype is None:
        return "-"
    name = mujoco.mj_id2name(model, objtype, index)
    return name if name else f"#{index}"


def model_diff(
    source: mujoco.MjModel, target: mujoco.MjModel, rtol: float = 1e-9, atol: float = 1e-12
) -> list[ParamDiff]:
    """The compared parameters that differ between two compiled models, row by row."""
    diffs = []
    for field, objtype in COMPARED_FIELDS:
        a, b = _field(source, field), _field(target, field)
        if a.shape != b.shape:
            diffs.append(ParamDiff(field, "(shape)", np.array(a.shape), np.array(b.shape)))
            continue
        if objtype is None:
            if not np.allclose(a, b, rtol=rtol, atol=atol):
                diffs.append(ParamDiff(field, "-", a, b))
            continue
        for i in range(a.shape[0]):
            if not np.allclose(a[i], b[i], rtol=rtol, atol=atol):
                diffs.append(ParamDiff(field, _element_name(source, objtype, i), a[i], b[i]))
    return diffs


def task_diff(task: str) -> list[ParamDiff]:
    return model_diff(compiled_model(task, "source"), compiled_model(task, "target"))


def dynamics_fingerprint(model: mujoco.MjModel, frame_skip: int, steps: int = 1000, seed: int = 0) -> str:
    """Hash of the qpos trajectory under fixed random controls from a fixed perturbed start."""
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0 + rng.uniform(-0.1, 0.1, model.nq)
    mujoco.mj_forward(model, data)
    low, high = model.actuator_ctrlrange.T
    controls = rng.uniform(low, high, (steps, model.nu))
    trajectory = np.empty((steps, model.nq))
    for t in range(steps):
        data.ctrl[:] = controls[t]
        mujoco.mj_step(model, data, nstep=frame_skip)
        trajectory[t] = data.qpos
    return hashlib.sha256(trajectory.tobytes()).hexdigest()


@dataclasses.dataclass
class TaskCheck:
    task: str
    obs_dim: int
    act_dim: int
    changed_params: int
    steps: int
    seconds: float
    fingerprint: str
    problems: list[str]


@dataclasses.dataclass
class CheckReport:
    results: list[TaskCheck]
    identical_dynamics: list[list[str]]
    """Groups of tasks whose target rollouts are bit-identical (same dynamics)."""
    seconds: float

    @property
    def failures(self) -> list[TaskCheck]:
        return [r for r in self.results if r.problems]


def check_task(
    task: str, steps: int = 100, seed: int = 0, source_fingerprint: str | None = None
) -> TaskCheck:
    start = time.perf_counter()
    spec = get_task(task)
    problems = []
    env = make(task)
    try:
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        for _ in range(steps):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            if not (np.all(np.isfinite(obs)) and np.isfinite(reward)):
                problems.append("non-finite observation or reward")
                break
            if terminated or truncated:
                obs, _ = env.reset()
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        frame_skip = env.unwrapped.frame_skip
    finally:
        env.close()
    if (obs_dim, act_dim) != (spec.robot_spec.obs_dim, spec.robot_spec.act_dim):
        problems.append(
            f"dims {obs_dim}/{act_dim}, expected {spec.robot_spec.obs_dim}/{spec.robot_spec.act_dim}"
        )
    changed = len(task_diff(task))
    if changed == 0:
        problems.append("the shift does not change the compiled model")
    fingerprint = dynamics_fingerprint(compiled_model(task), frame_skip)
    if source_fingerprint is not None and fingerprint == source_fingerprint:
        problems.append("target rollouts are identical to the source robot's")
    return TaskCheck(
        task, obs_dim, act_dim, changed, steps, time.perf_counter() - start, fingerprint, problems
    )


def check_tasks(
    names: Iterable[str], steps: int = 100, progress: Callable[[str], None] | None = None
) -> CheckReport:
    start = time.perf_counter()
    names = [get_task(n).name for n in names]
    source_prints: dict[str, str] = {}
    results = []
    for name in names:
        spec = get_task(name)
        if spec.robot not in source_prints:
            with make(name, "source") as env:
                frame_skip = env.unwrapped.frame_skip
            source_prints[spec.robot] = dynamics_fingerprint(compiled_model(name, "source"), frame_skip)
        results.append(check_task(name, steps=steps, source_fingerprint=source_prints[spec.robot]))
        if progress is not None:
            progress(name)
    groups = defaultdict(list)
    for r in results:
        groups[r.fingerprint].append(r.task)
    identical = [group for group in groups.values() if len(group) > 1]
    return CheckReport(results, identical, time.perf_counter() - start)
