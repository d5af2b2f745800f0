"""The ODRL tasks: registry, compiled shifted models against the spec's values, env behaviour."""

from __future__ import annotations

import math

import gymnasium
import mujoco
import numpy as np
import pytest

import mobody.envs as envs
from mobody.envs.inspect import check_tasks, task_diff
from mobody.envs.robots import ROBOTS
from mobody.errors import UnknownTaskError

ROBOT_NAMES = ("halfcheetah", "hopper", "walker2d", "ant")
KINEMATIC = {
    "halfcheetah": ("footjnt", "thighjnt"),
    "hopper": ("footjnt", "legjnt"),
    "walker2d": ("footjnt", "thighjnt"),
    "ant": ("anklejnt", "hipjnt"),
}
MORPH = {
    "halfcheetah": ("thigh", "torso"),
    "hopper": ("foot", "torso"),
    "walker2d": ("leg", "torso"),
    "ant": ("alllegs", "halflegs"),
}
LEVELS = ("easy", "medium", "hard")


def model(task: str, domain: str = "target") -> mujoco.MjModel:
    return envs.compiled_model(task, domain)


def geom(m: mujoco.MjModel, name: str):
    return m.geom(name)


def test_the_80_locomotion_and_12_adroit_task_names():
    expected = set()
    for robot in ROBOT_NAMES:
        for level in ("0.1", "0.5", "2.0", "5.0"):
            expected |= {f"{robot}-gravity-{level}", f"{robot}-friction-{level}"}
        for variant in KINEMATIC[robot]:
            expected |= {f"{robot}-kinematic-{variant}-{lv}" for lv in LEVELS}
        for variant in MORPH[robot]:
            expected |= {f"{robot}-morph-{variant}-{lv}" for lv in LEVELS}
    assert len(expected) == 80
    adroit = {
        f"{robot}-{shift}-{lv}"
        for robot in ("pen", "door")
        for shift in ("broken-joint", "shrink-finger")
        for lv in LEVELS
    }
    assert set(envs.tasks()) == expected | adroit
    assert len(envs.tasks()) == 92


@pytest.mark.parametrize("task", envs.tasks())
def test_every_task_builds_and_steps(task):
    spec = envs.get_task(task)
    for domain in ("target", "source"):
        env = envs.make(task, domain)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (spec.robot_spec.obs_dim,) == env.observation_space.shape
        assert env.action_space.shape == (spec.robot_spec.act_dim,)
        assert env.spec.max_episode_steps == spec.robot_spec.episode_steps
        for _ in range(5):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        env.close()
    assert task_diff(task), "the shift must change the compiled model"


def test_observation_and_action_dims():
    dims = {name: (r.obs_dim, r.act_dim) for name, r in ROBOTS.items()}
    assert dims == {
        "halfcheetah": (17, 6),
        "hopper": (11, 3),
        "walker2d": (17, 6),
        "ant": (27, 8),
        "pen": (45, 24),
        "door": (39, 28),
    }
    steps = {name: r.episode_steps for name, r in ROBOTS.items()}
    assert steps == {
        "halfcheetah": 1000,
        "hopper": 1000,
        "walker2d": 1000,
        "ant": 1000,
        "pen": 200,
        "door": 200,
    }


# --- gravity ---


@pytest.mark.parametrize("robot", ROBOT_NAMES)
@pytest.mark.parametrize("level,z", [("0.1", -0.981), ("2.0", -19.62), ("5.0", -49.05)])
def test_gravity_vector(robot, level, z):
    task = f"{robot}-gravity-{level}"
    np.testing.assert_allclose(model(task).opt.gravity, [0, 0, z])
    np.testing.assert_allclose(model(task, "source").opt.gravity, [0, 0, -9.81])
    # nothing else changes: timestep and integrator are kept
    assert model(task).opt.timestep == model(task, "source").opt.timestep
    assert model(task).opt.integrator == model(task, "source").opt.integrator
    assert [d.field for d in task_diff(task)] == ["opt.gravity"]


# --- friction ---


@pytest.mark.parametrize("level", ["0.1", "0.5", "2.0", "5.0"])
def test_friction_halfcheetah_ant_walker_scale_every_geom(level):
    f = float(level)
    for robot in ("halfcheetah", "ant", "walker2d"):
        target, source = model(f"{robot}-friction-{level}"), model(f"{robot}-friction-{level}", "source")
        np.testing.assert_allclose(target.geom_friction, source.geom_friction * f, rtol=1e-12)
    walker = model(f"walker2d-friction-{level}")
    np.testing.assert_allclose(geom(walker, "floor").friction, np.array([0.7, 0.1, 0.1]) * f)
    np.testing.assert_allclose(geom(walker, "foot_left_geom").friction[0], 1.9 * f)
    np.testing.assert_allclose(geom(walker, "foot_geom").friction[0], 0.9 * f)
    np.testing.assert_allclose(
        geom(model(f"halfcheetah-friction-{level}"), "floor").friction, np.array([0.4, 0.1, 0.1]) * f
    )
    np.testing.assert_allclose(
        geom(model(f"ant-friction-{level}"), "floor").friction, np.array([1, 0.5, 0.5]) * f
    )


@pytest.mark.parametrize("level,foot", [("0.1", 0.2), ("0.5", 1.0), ("2.0", 4.0), ("5.0", 10.0)])
def test_friction_hopper_floor_is_not_scaled(level, foot):
    m = model(f"hopper-friction-{level}")
    np.testing.assert_allclose(geom(m, "floor").friction, [1, 0.005, 0.0001])
    np.testing.assert_allclose(geom(m, "foot_geom").friction[0], foot)
    for name in ("torso_geom", "thigh_geom", "leg_geom"):
        np.testing.assert_allclose(geom(m, name).friction[0], 0.9 * float(level))
    source = model(f"hopper-friction-{level}", "source")
    np.testing.assert_allclose(geom(source, "foot_geom").friction[0], 2.0)


def test_walker_uses_the_original_model_not_walker2d_v5():
    # walker2d_v5.xml changed the right foot's friction to 1.9; ODRL's base has 0.9
    source = model("walker2d-gravity-0.5", "source")
    assert geom(source, "foot_geom").friction[0] == pytest.approx(0.9)
    assert geom(source, "foot_left_geom").friction[0] == pytest.approx(1.9)


# --- kinematic (joint ranges; compiled ranges are radians) ---

KINEMATIC_VALUES = [
    ("halfcheetah-kinematic-footjnt-easy", {"bfoot": (-0.32, 0.628), "ffoot": (-0.4, 0.4)}, False),
    ("halfcheetah-kinematic-thighjnt-hard", {"bthigh": (-0.104, 0.21), "fthigh": (-0.2, 0.14)}, False),
    ("hopper-kinematic-footjnt-medium", {"foot_joint": (-22.5, 22.5)}, True),
    ("hopper-kinematic-legjnt-hard", {"leg_joint": (-30, 0)}, True),
    ("walker2d-kinematic-footjnt-hard", {"foot_joint": (-9, 9), "foot_left_joint": (-9, 9)}, True),
    ("walker2d-kinematic-thighjnt-easy", {"thigh_joint": (-120, 0), "thigh_left_joint": (-120, 0)}, True),
    (
        "ant-kinematic-anklejnt-medium",
        {"ankle_1": (30, 50), "ankle_2": (-50, -30), "ankle_3": (-50, -30), "ankle_4": (30, 50)},
        True,
    ),
    ("ant-kinematic-hipjnt-hard", {f"hip_{i}": (-6, 6) for i in range(1, 5)}, True),
]


@pytest.mark.parametrize("task,ranges,degrees", KINEMATIC_VALUES)
def test_joint_ranges(task, ranges, degrees):
    target, source = model(task), model(task, "source")
    for joint, expected in ranges.items():
        expected = np.radians(expected) if degrees else np.array(expected)
        np.testing.assert_allclose(target.joint(joint).range, expected, rtol=1e-9, atol=1e-12)
        assert not np.allclose(source.joint(joint).range, expected)
    changed = {d.element for d in task_diff(task)}
    assert changed == set(ranges)


# --- morphology (values the spec checked on compiled models) ---


def _capsule_length(m, name):
    return 2 * geom(m, name).size[1]


@pytest.mark.parametrize(
    "level,bthigh,fthigh", [("easy", 0.156, 0.135), ("medium", 0.113, 0.106), ("hard", 0.028, 0.064)]
)
def test_halfcheetah_thigh_morph(level, bthigh, fthigh):
    m = model(f"halfcheetah-morph-thigh-{level}")
    assert _capsule_length(m, "bthigh") == pytest.approx(bthigh, abs=1e-3)
    assert _capsule_length(m, "fthigh") == pytest.approx(fthigh, abs=1e-3)
    # the shins shorten at every level (an ODRL quirk)
    assert _capsule_length(m, "bshin") == pytest.approx(0.1985, abs=1e-4)
    assert _capsule_length(m, "fshin") == pytest.approx(0.1703, abs=1e-4)
    source = model(f"halfcheetah-morph-thigh-{level}", "source")
    assert _capsule_length(source, "bthigh") == pytest.approx(0.29)
    assert _capsule_length(source, "bshin") == pytest.approx(0.30)


@pytest.mark.parametrize("level,half", [("easy", 0.4), ("medium", 0.25), ("hard", 0.1)])
def test_halfcheetah_torso_morph(level, half):
    m = model(f"halfcheetah-morph-torso-{level}")
    assert geom(m, "torso").size[1] == pytest.approx(half)
    assert m.body("bthigh").pos[0] == pytest.approx(-half)
    assert m.body("fthigh").pos[0] == pytest.approx(half)
    assert m.body_mass.sum() == pytest.approx(14.0)  # settotalmass kept, masses redistributed
    assert geom(model(f"halfcheetah-morph-torso-{level}", "source"), "torso").size[1] == pytest.approx(0.5)


@pytest.mark.parametrize(
    "level,pos_z,size,hopper_mass,walker_mass",
    [
        ("easy", 0.04, (0.075, 0.24), 22.40, 30.26),
        ("medium", 0.12, (0.1, 0.32), 36.45, 44.31),
        ("hard", 0.2, (0.125, 0.4), 59.61, 67.46),
    ],
)
def test_hopper_walker_torso_morph(level, pos_z, size, hopper_mass, walker_mass):
    for robot, mass, base_mass in (("hopper", hopper_mass, 15.82), ("walker2d", walker_mass, 23.68)):
        m = model(f"{robot}-morph-torso-{level}")
        np.testing.assert_allclose(geom(m, "torso_geom").pos, [0, 0, pos_z], atol=1e-9)
        np.testing.assert_allclose(geom(m, "torso_geom").size[:2], size, atol=1e-9)
        assert m.body_mass.sum() == pytest.approx(mass, abs=0.01)
        assert model(f"{robot}-morph-torso-{level}", "source").body_mass.sum() == pytest.approx(
            base_mass, abs=0.01
        )


@pytest.mark.parametrize(
    "level,pos_x,size,mass",
    [
        ("easy", -0.078, (0.048, 0.156), 13.23),
        ("medium", -0.091, (0.036, 0.117), 11.65),
        ("hard", -0.104, (0.024, 0.078), 10.84),
    ],
)
def test_hopper_foot_morph(level, pos_x, size, mass):
    m = model(f"hopper-morph-foot-{level}")
    np.testing.assert_allclose(geom(m, "foot_geom").pos, [pos_x, 0, 0.1], atol=1e-9)
    np.testing.assert_allclose(geom(m, "foot_geom").size[:2], size, atol=1e-9)
    assert geom(m, "foot_geom").friction[0] == pytest.approx(2.0)
    assert m.body_mass.sum() == pytest.approx(mass, abs=0.01)


@pytest.mark.parametrize(
    "level,thigh_half,shin_half,knee_z,mass",
    [
        ("easy", 0.275, 0.2, 0.15, 24.24),
        ("medium", 0.35, 0.125, 0.0, 25.09),
        ("hard", 0.425, 0.05, -0.15, 25.94),
    ],
)
def test_walker_leg_morph(level, thigh_half, shin_half, knee_z, mass):
    m = model(f"walker2d-morph-leg-{level}")
    for side in ("", "_left"):
        assert geom(m, f"thigh{side}_geom").size[1] == pytest.approx(thigh_half)
        assert geom(m, f"leg{side}_geom").size[1] == pytest.approx(shin_half)
        assert m.joint(f"leg{side}_joint").pos[2] == pytest.approx(knee_z)
        # total leg length unchanged
        assert 2 * (thigh_half + shin_half) == pytest.approx(2 * (0.225 + 0.25))
    assert m.body_mass.sum() == pytest.approx(mass, abs=0.01)


@pytest.mark.parametrize(
    "level,end,mass", [("easy", 0.32, 0.865), ("medium", 0.2, 0.797), ("hard", 0.08, 0.729)]
)
def test_ant_leg_morphs(level, end, mass):
    full = math.hypot(0.4, 0.4)
    alllegs, halflegs = model(f"ant-morph-alllegs-{level}"), model(f"ant-morph-halflegs-{level}")
    for name in ("left_ankle_geom", "right_ankle_geom", "third_ankle_geom", "fourth_ankle_geom"):
        assert _capsule_length(alllegs, name) == pytest.approx(math.hypot(end, end))
    for name in ("left_ankle_geom", "right_ankle_geom"):
        assert _capsule_length(halflegs, name) == pytest.approx(math.hypot(end, end))
    for name in ("third_ankle_geom", "fourth_ankle_geom"):
        assert _capsule_length(halflegs, name) == pytest.approx(full)
    assert alllegs.body_mass.sum() == pytest.approx(mass, abs=1e-3)
    assert model(f"ant-morph-alllegs-{level}", "source").body_mass.sum() == pytest.approx(0.911, abs=1e-3)


# --- source robots are Gymnasium's own base models ---


@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_source_compiles_like_gymnasium_base(robot, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the original cheetah file logs a deprecation to MUJOCO_LOG.TXT
    base = mujoco.MjModel.from_xml_path(ROBOTS[robot].base_xml_path)
    ours = model(f"{robot}-gravity-0.5", "source")
    for field in (
        "body_mass",
        "body_inertia",
        "body_pos",
        "geom_size",
        "geom_friction",
        "jnt_range",
        "actuator_gear",
    ):
        np.testing.assert_allclose(getattr(ours, field), getattr(base, field), rtol=1e-12, atol=1e-15)


def test_building_halfcheetah_leaves_no_mujoco_log(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    envs.make("halfcheetah-morph-torso-hard").reset(seed=0)
    envs.compiled_model("halfcheetah-gravity-0.1", "source")
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


# --- API, options and errors ---


def test_gymnasium_registration():
    env = gymnasium.make("mobody/hopper-kinematic-legjnt-hard")
    assert env.spec.max_episode_steps == 1000
    np.testing.assert_allclose(env.unwrapped.model.joint("leg_joint").range, np.radians([-30, 0]))
    source = gymnasium.make("mobody/hopper-kinematic-legjnt-hard", domain="source")
    np.testing.assert_allclose(source.unwrapped.model.joint("leg_joint").range, np.radians([-150, 0]))


def test_odrl_spelling_is_accepted():
    assert envs.get_task("Walker2d_friction_0.5").name == "walker2d-friction-0.5"


def test_unknown_task_suggests_close_names():
    with pytest.raises(UnknownTaskError) as info:
        envs.make("hoper-friction-0.5")
    message = str(info.value)
    assert "\n" not in message
    assert "hopper-friction-0.5" in message and "did you mean" in message


def test_unknown_domain_and_bad_options():
    with pytest.raises(Exception, match="domain"):
        envs.make("hopper-gravity-0.5", domain="shifted")
    with pytest.raises(Exception, match="healthy_reward"):
        envs.make("hopper-gravity-0.5", healthy_reward="v4")
    with pytest.raises(Exception, match="ant_obs_dim"):
        envs.make("hopper-gravity-0.5", ant_obs_dim=111)
    with pytest.raises(Exception, match="ant_obs_dim"):
        envs.make("ant-gravity-0.5", ant_obs_dim=105)


def test_ant_parity_defaults_and_odrl_padding():
    env = envs.make("ant-friction-0.5")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (27,)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["reward_contact"] == 0.0  # no contact cost, as under ODRL's stack
    padded = envs.make("ant-friction-0.5", ant_obs_dim=111)
    obs_padded, _ = padded.reset(seed=0)
    assert obs_padded.shape == (111,) == padded.observation_space.shape
    np.testing.assert_array_equal(obs_padded[:27], obs)
    assert not obs_padded[27:].any()


@pytest.mark.parametrize("task", ["hopper-gravity-2.0", "walker2d-gravity-5.0"])
def test_v3_healthy_reward_pays_the_terminating_step(task):
    rewards = {}
    for semantics in ("v3", "v5"):
        env = envs.make(task, healthy_reward=semantics)
        env.reset(seed=3)
        rng = np.random.default_rng(3)
        trace = []
        for _ in range(1000):
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            trace.append((reward, terminated))
            if terminated or truncated:
                break
        rewards[semantics] = trace
    v3, v5 = rewards["v3"], rewards["v5"]
    assert len(v3) == len(v5) and v3[-1][1] and v5[-1][1], "a random policy falls over"
    np.testing.assert_allclose([r for r, _ in v3[:-1]], [r for r, _ in v5[:-1]])
    assert v3[-1][0] - v5[-1][0] == pytest.approx(1.0)


# --- reference scores ---


def test_normalized_score_arithmetic():
    task = envs.get_task("halfcheetah-friction-0.1")
    assert (task.ref_random, task.ref_expert) == (-280.178953, 41696.546875)
    assert envs.normalized_score(task.name, task.ref_random) == pytest.approx(0.0)
    assert envs.normalized_score(task.name, task.ref_expert) == pytest.approx(100.0)
    scores = envs.normalized_score("hopper-morph-foot-hard", [-26.3360015397715, 3234.3, 1604.0])
    np.testing.assert_allclose(
        scores, [0.0, 100.0, 100 * (1604.0 + 26.3360015397715) / (3234.3 + 26.3360015397715)]
    )
    assert isinstance(envs.normalized_score("hopper-gravity-0.5", 100.0), float)


def test_reference_scores_follow_odrl_table():
    refs = {name: (envs.get_task(name).ref_random, envs.get_task(name).ref_expert) for name in envs.tasks()}
    assert refs["walker2d-gravity-0.1"] == (10.079455055289959, 2074.904)
    assert refs["walker2d-kinematic-footjnt-easy"] == (10.079455055289959, 4592.3)
    assert refs["ant-gravity-2.0"] == (-325.6, 6705.12)
    assert refs["ant-morph-alllegs-hard"] == (-325.6, 5139.832)
    assert refs["halfcheetah-gravity-0.5"] == refs["halfcheetah-gravity-2.0"] == (-280.178953, 9509.15)
    assert {refs[t] for t in envs.tasks() if t.startswith("hopper")} == {(-26.3360015397715, 3234.3)}


# --- the check command's dynamics comparison ---


def test_check_finds_the_hopper_friction_no_op():
    friction = [f"hopper-friction-{lv}" for lv in ("0.1", "0.5", "2.0", "5.0")]
    report = check_tasks(friction + ["walker2d-friction-0.1", "walker2d-friction-0.5"], steps=10)
    assert not report.failures
    assert report.identical_dynamics == [["hopper-friction-0.1", "hopper-friction-0.5"]]
    assert "same dynamics" in envs.get_task("hopper-friction-0.1").note


@pytest.mark.parametrize(
    "task,domain,kwargs",
    [
        ("hopper-gravity-2.0", "target", {}),
        ("halfcheetah-morph-thigh-hard", "target", {}),
        ("walker2d-friction-0.5", "source", {}),
        ("ant-gravity-0.5", "target", {"ant_obs_dim": 111}),
    ],
)
def test_a_shifted_env_pickles_into_the_same_robot(task, domain, kwargs):
    """Gymnasium's EzPickle would pass v5's arguments by position, which our classes do not take:
    they record theirs by name, so a pickled env (a worker process, a saved object) is the same."""
    import pickle

    env = envs.make(task, domain, **kwargs).unwrapped
    copy = pickle.loads(pickle.dumps(env))
    assert type(copy) is type(env) and copy.observation_space == env.observation_space
    np.testing.assert_array_equal(copy.model.opt.gravity, env.model.opt.gravity)
    np.testing.assert_array_equal(copy.model.geom_friction, env.model.geom_friction)
    np.testing.assert_array_equal(copy.model.geom_size, env.model.geom_size)
    first, second = env.reset(seed=3)[0], copy.reset(seed=3)[0]
    np.testing.assert_array_equal(first, second)
    action = np.full(env.action_space.shape, 0.3)
    np.testing.assert_array_equal(env.step(action)[0], copy.step(action)[0])
