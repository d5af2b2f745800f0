"""Termination functions agree with the environments' own `terminated`, in NumPy and JAX."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mobody.envs as envs

# one target task per robot, plus a source env (termination does not depend on the shift)
CASES = [
    ("halfcheetah-gravity-2.0", "target"),
    ("hopper-gravity-2.0", "target"),
    ("hopper-morph-torso-hard", "source"),
    ("walker2d-friction-0.5", "target"),
    ("ant-gravity-5.0", "target"),
    ("ant-morph-alllegs-hard", "source"),
]


def visited_states(task: str, domain: str, seed: int = 0, random_steps: int = 600, perturbed: int = 300):
    """(next_obs, terminated) from random rollouts and from steps out of perturbed states,
    many of which are unhealthy (height and angle pushed outside the healthy ranges)."""
    env = envs.make(task, domain)
    raw = env.unwrapped
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    next_obs, terminated = [], []
    for _ in range(random_steps):
        obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        next_obs.append(obs)
        terminated.append(term)
        if term or trunc:
            env.reset()
    height = 2 if envs.get_task(task).robot == "ant" else 1
    for _ in range(perturbed):
        env.reset()
        qpos, qvel = raw.data.qpos.copy(), raw.data.qvel.copy()
        qpos[height] = rng.uniform(0.0, 2.5)
        qpos[height + 1] += rng.uniform(-1.5, 1.5)  # tilt (hopper/walker angle; ant quaternion part)
        qvel += rng.normal(0, 2.0, qvel.shape)
        raw.set_state(qpos, qvel)
        obs, _, term, _, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        next_obs.append(obs)
        terminated.append(term)
    env.close()
    return np.array(next_obs), np.array(terminated)


@pytest.mark.parametrize("task,domain", CASES)
def test_termination_fn_matches_env(task, domain):
    next_obs, terminated = visited_states(task, domain)
    robot = envs.get_task(task).robot
    if robot == "halfcheetah":
        assert not terminated.any()
    else:
        assert terminated.any() and (~terminated).any(), "the sample must hold healthy and unhealthy states"
    numpy_fn = envs.termination_fn(task, "numpy")
    np.testing.assert_array_equal(numpy_fn(next_obs), terminated)
    jax_fn = jax.jit(envs.termination_fn(robot, "jax"))
    np.testing.assert_array_equal(np.asarray(jax_fn(jnp.asarray(next_obs))), terminated)


def test_termination_fn_on_padded_ant_observations():
    fn = envs.termination_fn("ant")
    obs = np.zeros((3, 111))
    obs[:, 0] = [0.1, 0.5, 1.2]
    np.testing.assert_array_equal(fn(obs), [True, False, True])
    obs[1, 50] = np.nan
    assert fn(obs)[1]


def test_termination_fn_keeps_batch_shape_and_rejects_bad_backend():
    fn = envs.termination_fn("walker2d")
    assert fn(np.zeros((4, 5, 17))).shape == (4, 5)
    assert fn(np.ones(17) * 1.0).shape == ()
    with pytest.raises(ValueError, match="backend"):
        envs.termination_fn("walker2d", "torch")


def test_hopper_height_outside_the_envs_open_range_terminates():
    """The env's healthy_z_range is (0.7, inf), open at both ends: an infinite height (a diverged
    model row) terminates, as NaN does."""
    obs = np.zeros((4, 11))
    obs[:, 0] = [1.2, np.inf, np.nan, 0.7]
    for fn in (envs.termination_fn("hopper"), jax.jit(envs.termination_fn("hopper", "jax"))):
        np.testing.assert_array_equal(np.asarray(fn(obs)), [False, True, True, True])
