"""Adroit pen and door: every shifted value on the compiled models, ODRL's episode rules, and
parity with Gymnasium-Robotics' AdroitHand*-v1 on the unchanged hand."""

from __future__ import annotations

import json
import warnings

import gymnasium
import jax.numpy as jnp
import numpy as np
import pytest

import mobody.envs as envs
from mobody.envs.adroit import PEN_DROP_HEIGHT, PEN_Z_INDEX, euler2quat
from mobody.envs.robots import ROBOTS

LEVELS = {"easy": 0.5, "medium": 0.25, "hard": 0.125}
ROBOTS_ADROIT = ("pen", "door")
# spec odrl-envs.md §2.1: base ranges of the joints broken_joint narrows
BROKEN = {
    "FFJ3": (-0.436, 0.436),
    "FFJ2": (0.0, 1.571),
    "FFJ1": (0.0, 1.571),
    "FFJ0": (0.0, 1.571),
    "THJ4": (-1.047, 1.047),
    "THJ3": (0.0, 1.309),
    "THJ2": (-0.262, 0.262),
    "THJ1": (-0.524, 0.524),
    "THJ0": (-1.571, 0.0),
}
# ODRL's XMLs (spec §2.1's table): THJ0's lower bound is -1.57 x factor, not -1.571 x factor
ODRL_THJ0_LOW = {"easy": -0.785, "medium": -0.3925, "hard": -0.19625}
FINGERS = ("ff", "mf", "rf", "lf")
# spec §2.2: total model mass, shifted or not
TOTAL_MASS = {"pen": 65.8993, "door": 79.4072}


def model(task: str, domain: str = "target"):
    return envs.compiled_model(task, domain)


def quiet_make(gym_id: str):
    import gymnasium_robotics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gymnasium.register_envs(gymnasium_robotics)
        return gymnasium.make(gym_id)


# --- the shifted models ---


@pytest.mark.parametrize("robot", ROBOTS_ADROIT)
@pytest.mark.parametrize("level", LEVELS)
def test_broken_joint_scales_the_index_finger_and_thumb_ranges_only(robot, level):
    source, target = model(f"{robot}-broken-joint-{level}", "source"), model(f"{robot}-broken-joint-{level}")
    factor = LEVELS[level]
    for joint, (low, high) in BROKEN.items():
        np.testing.assert_allclose(source.joint(joint).range, (low, high), atol=1e-12)
        low = ODRL_THJ0_LOW[level] if joint == "THJ0" else low * factor
        np.testing.assert_allclose(target.joint(joint).range, (low, high * factor), atol=1e-12)
    for j in range(source.njnt):
        if source.joint(j).name not in BROKEN:
            np.testing.assert_array_equal(target.jnt_range[j], source.jnt_range[j])
    for field in ("actuator_ctrlrange", "body_pos", "body_mass", "geom_size", "body_ipos"):
        np.testing.assert_array_equal(getattr(target, field), getattr(source, field), err_msg=field)
    assert target.joint("FFJ2").limited and target.joint("THJ0").limited


@pytest.mark.parametrize("robot", ROBOTS_ADROIT)
@pytest.mark.parametrize("level", LEVELS)
def test_shrink_finger_shortens_the_four_fingers_along_their_length(robot, level):
    task = f"{robot}-shrink-finger-{level}"
    source, target = model(task, "source"), model(task)
    k = LEVELS[level]
    z = np.array([1.0, 1.0, k])  # only the z components (along the finger) scale
    for f in FINGERS:
        for segment in ("proximal", "middle", "distal"):
            body = f"{f}{segment}"
            if segment != "proximal":
                expected = source.body(body).pos * z
                if (f, segment, level) == ("lf", "distal", "hard"):
                    expected = np.array([0.0, 0.0, 0.03125])  # ODRL's value, kept for parity
                np.testing.assert_allclose(target.body(body).pos, expected, atol=1e-12, err_msg=body)
            np.testing.assert_allclose(target.body(body).ipos, source.body(body).ipos * z, atol=1e-12)
            capsule = f"C_{body}"
            np.testing.assert_allclose(
                target.geom(capsule).size[:2], source.geom(capsule).size[:2] * [1.0, k]
            )
            np.testing.assert_allclose(target.geom(capsule).pos, source.geom(capsule).pos * z, atol=1e-12)
            # masses, inertias and radii unchanged
            assert target.body(body).mass == source.body(body).mass
            np.testing.assert_array_equal(target.body(body).inertia, source.body(body).inertia)
            assert target.geom(capsule).size[0] == source.geom(capsule).size[0]
        np.testing.assert_allclose(target.site(f"S_{f}tip").pos, source.site(f"S_{f}tip").pos * z, atol=1e-12)
    np.testing.assert_allclose(target.body("lfknuckle").pos, source.body("lfknuckle").pos * z, atol=1e-12)
    # the base values of spec §2.2 and the unchanged thumb and palm knuckles
    assert source.body("ffmiddle").pos[2] == 0.045 and source.geom("C_ffproximal").size[1] == 0.0225
    for body in ("thproximal", "thhub", "thmiddle", "thdistal", "ffknuckle", "mfknuckle", "rfknuckle"):
        np.testing.assert_array_equal(target.body(body).pos, source.body(body).pos)
    np.testing.assert_array_equal(target.site("Tch_mfproximal").pos, source.site("Tch_mfproximal").pos)
    assert (
        round(float(target.body_mass.sum()), 4)
        == round(float(source.body_mass.sum()), 4)
        == TOTAL_MASS[robot]
    )
    np.testing.assert_array_equal(target.jnt_range, source.jnt_range)


def test_the_source_hand_is_gymnasium_robotics_model():
    import mujoco

    from mobody.envs.adroit import assets_dir

    for robot in ROBOTS_ADROIT:
        base = mujoco.MjModel.from_xml_path(f"{assets_dir()}/adroit_{robot}.xml")
        ours = model(f"{robot}-broken-joint-easy", "source")
        for field in (
            "body_mass",
            "body_pos",
            "geom_size",
            "jnt_range",
            "actuator_ctrlrange",
            "nmesh",
            "ntex",
        ):
            np.testing.assert_array_equal(getattr(ours, field), getattr(base, field), err_msg=field)


def test_every_adroit_level_is_distinct_dynamics():
    from mobody.envs.inspect import check_tasks

    names = [t for t in envs.tasks() if envs.get_task(t).robot == "pen"]
    report = check_tasks(names, steps=5)
    assert not report.failures and report.identical_dynamics == []


# --- the episode rules ---


def test_episodes_last_200_steps_and_dims_and_references():
    for robot, (obs, act) in {"pen": (45, 24), "door": (39, 28)}.items():
        task = envs.get_task(f"{robot}-broken-joint-hard")
        assert (ROBOTS[robot].obs_dim, ROBOTS[robot].act_dim, ROBOTS[robot].episode_steps) == (obs, act, 200)
        for domain in ("source", "target"):
            env = envs.make(task.name, domain)
            assert env.spec.max_episode_steps == 200
            assert env.observation_space.shape == (obs,) and env.action_space.shape == (act,)
            assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
            env.close()
    assert envs.get_task("pen-shrink-finger-medium").ref_random == -12.172796387517222
    assert envs.get_task("door-shrink-finger-hard").ref_expert == 2880.5693087298737
    assert envs.normalized_score("door-broken-joint-easy", 2880.5693087298737) == pytest.approx(100.0)


def _run(env, seed: int, steps: int, scale: float = 1.0):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(steps):
        action = (scale * rng.uniform(-1, 1, env.action_space.shape)).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, reward, next_obs, terminated, truncated))
        obs = next_obs
        if terminated or truncated:
            break
    return rows


@pytest.mark.parametrize("task", ["pen-broken-joint-hard", "pen-shrink-finger-easy"])
def test_pen_terminates_exactly_when_dropped_and_the_rule_agrees(task):
    numpy_rule, jax_rule = envs.termination_fn(task), envs.termination_fn(task, "jax")
    dropped_any = False
    for domain in ("source", "target"):
        env = envs.make(task, domain)
        for seed in range(3):
            rows = _run(env, seed, 200)
            next_obs = np.stack([r[3] for r in rows])
            terminated = np.array([r[4] for r in rows])
            np.testing.assert_array_equal(terminated, next_obs[:, PEN_Z_INDEX] < PEN_DROP_HEIGHT)
            np.testing.assert_array_equal(numpy_rule(next_obs), terminated)
            np.testing.assert_array_equal(np.asarray(jax_rule(jnp.asarray(next_obs))), terminated)
            rewards = np.array([r[2] for r in rows])
            if terminated[-1]:
                dropped_any = True
                assert rewards[-1] < -4.0  # the -5 drop penalty, with -dist + similarity in [-2, 1]
        env.close()
    assert dropped_any, "random actions drop the pen within 200 steps"


def test_door_never_terminates_and_the_rule_agrees():
    env = envs.make("door-shrink-finger-hard")
    rows = _run(env, 0, 250)
    assert len(rows) == 200 and rows[-1][5] and not any(r[4] for r in rows)
    next_obs = np.stack([r[3] for r in rows])
    assert not envs.termination_fn("door-broken-joint-easy")(next_obs).any()
    assert not np.asarray(envs.termination_fn("door-broken-joint-easy", "jax")(jnp.asarray(next_obs))).any()


# --- parity with Gymnasium-Robotics (unchanged hand) ---


def test_pen_matches_gymnasium_robotics_until_the_drop():
    ours, theirs = envs.make("pen-broken-joint-easy", "source"), quiet_make("AdroitHandPen-v1")
    for seed in (0, 1):
        a, b = ours.reset(seed=seed)[0], theirs.reset(seed=seed)[0]
        np.testing.assert_array_equal(a, b)
        rng = np.random.default_rng(seed)
        for _ in range(200):
            action = rng.uniform(-1, 1, 24).astype(np.float32)
            a, ra, terminated, _, _ = ours.step(action)
            b, rb, theirs_terminated, _, _ = theirs.step(action)
            np.testing.assert_array_equal(a, b)
            assert ra == rb and not theirs_terminated  # Gymnasium-Robotics never ends the episode
            if terminated:
                break
        assert terminated


def test_door_matches_gymnasium_robotics_but_for_the_corrected_distance_term():
    ours, theirs = envs.make("door-broken-joint-easy", "source"), quiet_make("AdroitHandDoor-v1")
    a, b = ours.reset(seed=4)[0], theirs.reset(seed=4)[0]
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(0)
    for _ in range(50):
        action = rng.uniform(-1, 1, 28).astype(np.float32)
        a, ra, _, _, _ = ours.step(action)
        b, rb, _, _, _ = theirs.step(action)
        np.testing.assert_array_equal(a, b)
        palm_minus_handle = a[35:38]  # obs: qpos[1:-2] (27), latch, hinge, palm, handle, palm - handle, open
        # ODRL: -0.1 ||palm - handle||; Gymnasium-Robotics' door v1: +0.1 ||palm - handle||
        assert ra == pytest.approx(rb - 0.2 * np.linalg.norm(palm_minus_handle), abs=1e-9)


def test_euler2quat_matches_mujoco():
    import mujoco

    for roll, pitch in [(0.3, -0.7), (-1.0, 1.0), (0.0, 0.0)]:
        quat = np.empty(4)
        mujoco.mju_euler2Quat(quat, np.array([roll, pitch, 0.0]), "xyz")  # lower case: extrinsic
        np.testing.assert_allclose(euler2quat(np.array([roll, pitch, 0.0])), quat, atol=1e-12)


def test_adroit_specs_serialise():
    env = envs.make("door-shrink-finger-medium")
    spec = gymnasium.envs.registration.EnvSpec.from_json(env.spec.to_json())
    remade = gymnasium.make(spec)
    assert remade.observation_space.shape == (39,) and remade.spec.max_episode_steps == 200
    assert json.loads(env.spec.to_json())["entry_point"] == "mobody.envs.registry:gym_entry_point"
