"""Offline selectors: FQE at the start states and on held-out episodes, the model value in
rollouts of MOBODY's learned model, and the report's rank correlation and regret per selector."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody.bench.experiment_tables import selector_table, sweep_tables
from mobody.bench.stats import ranks, spearman
from mobody.offline_eval import FQEConfig, episode_split, fqe_value

TASK = "hopper-gravity-2.0"


def test_spearman_and_ranks():
    np.testing.assert_array_equal(ranks([3.0, 1.0, 2.0, 2.0]), [4.0, 1.0, 2.5, 2.5])
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # rho = 1 - 6 sum d^2 / (n (n^2 - 1)): ranks (1,2,3,4) vs (2,1,4,3): d^2 sums to 4
    assert spearman([1, 2, 3, 4], [2, 1, 4, 3]) == pytest.approx(1 - 6 * 4 / (4 * 15))
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3])) and np.isnan(spearman([1], [2]))


def test_the_polyak_rate_carries_the_backups_asked_for():
    assert FQEConfig().polyak_rate() == pytest.approx(300 / 10_000)
    assert FQEConfig(steps=100).polyak_rate() == 1.0  # at most one full copy per step
    assert FQEConfig(tau=0.005).polyak_rate() == 0.005
    with pytest.raises(Exception, match="holdout_fraction"):
        FQEConfig(holdout_fraction=1.0)


def test_held_out_episodes_are_whole_episodes():
    starts = np.array([0, 10, 25, 40, 70])  # 5 episodes in 100 rows
    held = episode_split(starts, 100, 0.4, seed=3)
    episode = np.searchsorted(starts, np.arange(100), side="right") - 1
    held_episodes = set(episode[held])
    assert len(held_episodes) == 2
    for e in range(5):  # an episode is held out whole or not at all
        assert held[episode == e].all() or not held[episode == e].any()
    with pytest.raises(Exception, match="2 episodes"):
        episode_split(np.array([0]), 10, 0.5, 0)


def chain_rows(n_episodes: int, length: int, rng) -> tuple[dict, np.ndarray]:
    """Episodes on a line: state x_t, reward x_t, next state x_t + 1; each starts at x = 0 and the
    last row of each terminates. Any policy's value at a state x with h rows to go is
    sum_k gamma^k (x + k) over the rest of its episode."""
    obs, nxt, rew, term = [], [], [], []
    for _ in range(n_episodes):
        for t in range(length):
            obs.append([t / length]), nxt.append([(t + 1) / length]), rew.append(t / length)
            term.append(t == length - 1)
    rows = {
        "observations": np.array(obs, np.float32),
        "actions": rng.uniform(-1, 1, (len(obs), 1)).astype(np.float32),
        "next_observations": np.array(nxt, np.float32),
        "rewards": np.array(rew, np.float32),
        "terminals": np.array(term, np.float32),
    }
    return rows, np.arange(n_episodes) * length


def test_fqe_reads_its_value_at_the_start_states_and_on_held_out_episodes():
    rng = np.random.default_rng(0)
    length, gamma = 5, 0.5
    rows, starts = chain_rows(40, length, rng)
    config = FQEConfig(steps=4_000, hidden_dims=(64, 64), discount=gamma, lr=1e-3, backups=200)
    policy = lambda obs: jnp.zeros((obs.shape[0], 1))  # noqa: E731
    found = fqe_value(policy, rows, config, starts=starts)
    x = np.arange(length) / length
    true = np.array([sum(gamma**k * x[t + k] for k in range(length - t)) for t in range(length)])
    assert found["start_states"] == 40
    assert found["value_start"] == pytest.approx(true[0], abs=0.05)
    assert found["value"] == pytest.approx(true.mean(), abs=0.05)
    held = fqe_value(policy, rows, dataclasses.replace(config, holdout_fraction=0.25), starts=starts)
    assert held["start_states"] == 10  # a quarter of the 40 episodes, read on their own states
    assert held["value_start"] == pytest.approx(true[0], abs=0.05)


def test_the_model_value_is_the_discounted_return_of_the_models_rollouts():
    """policy_value against a step-by-step loop of the same model steps and keys."""
    from mobody.algos import mobody as mobody_algo
    from mobody.algos.base import Spec
    from mobody.algos.protocol import untrained_models
    from mobody.dynamics import latent

    config = mobody_algo.smoke(mobody_algo.Config())
    spec = Spec(11, 3, 10, TASK)
    models = untrained_models(mobody_algo, config, spec, jax.random.PRNGKey(0))
    dynamics = next(m for m in models.values() if isinstance(m, latent.LatentDynamics))
    policy = lambda obs: jnp.tanh(obs[:, :3])  # noqa: E731
    done = lambda obs: obs[:, 0] > 0.5  # noqa: E731 - some rollouts stop
    starts = np.random.default_rng(1).normal(size=(6, 11)).astype(np.float32) * 0.3
    key, gamma, horizon = jax.random.PRNGKey(4), 0.9, 4
    found = latent.policy_value(dynamics, policy, starts, horizon, gamma, done, key)
    obs, alive, total, us, steps = jnp.asarray(starts), np.ones(6), np.zeros(6), 0.0, 0.0
    for t, k in enumerate(jax.random.split(key, horizon)):
        obs, reward, u = latent.step(dynamics, obs, policy(obs), k, penalty=0.0)
        total += alive * gamma**t * np.asarray(reward)
        us, steps = us + float((alive * np.asarray(u)).sum()), steps + alive.sum()
        alive = alive * (1 - np.asarray(done(obs), np.float32))
    assert found["value"] == pytest.approx(float(total.mean()), rel=1e-4, abs=1e-5)
    assert found["disagreement"] == pytest.approx(us / steps, rel=1e-4)


def selection_record(variant, score, values):
    return {
        "cell": {"algo": "td3bc", "task": TASK, "seed": 0, "variant": [variant]},
        "final_score": score,
        "last5_score": score,
        "offline_value": values.get("fqe"),
        "offline_values": values,
    }


def test_the_report_scores_each_selector_by_rank_correlation_and_regret():
    records = [
        selection_record("alpha=1", 10.0, {"fqe": 1.0, "fqe_start": 3.0}),
        selection_record("alpha=2", 30.0, {"fqe": 2.0, "fqe_start": 1.0}),
        selection_record("alpha=4", 20.0, {"fqe": 3.0, "fqe_start": 2.0}),
    ]
    *_, table = sweep_tables(records)
    assert table.header == ["task", "points", "random pick: regret", "FQE, start states", "FQE, all states"]
    row = table.rows[0]
    # a random point's expected regret: 30 - mean(10, 30, 20) = 10
    assert row[2] == "10.00"
    # FQE at the starts ranks (3, 1, 2) against scores (1, 3, 2): rho -1; it picks alpha=1 (10): regret 20
    assert row[:2] == [TASK, "3"] and row[3] == "ρ -1.00, regret 20.00"
    # over all states (1, 2, 3) against (1, 3, 2): rho 0.5; it picks alpha=4 (20): regret 10
    assert row[4] == "ρ 0.50, regret 10.00"
    assert table.rows[-1][:3] == ["mean over tasks", "", "10.00"]
    # an old record (offline_value only) still counts as FQE over all states
    old = [r | {"offline_values": None} for r in records]
    groups = {(TASK, (r["cell"]["variant"][0],)): [r] for r in old}
    score = {k: g[0]["final_score"] for k, g in groups.items()}
    assert selector_table("td3bc", groups, [TASK], score, "final_score").header[3:] == ["FQE, all states"]
