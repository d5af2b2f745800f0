"""REAG: the Decision Transformer's causal masking, returns-to-go and windows at episode ends,
the return transport on synthetic Gaussians, the evaluation context, and runs end to end."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody.algos import reag, reag_labels
from mobody.algos.base import Spec
from mobody.algos.registry import ALGORITHMS
from mobody.cli import main
from mobody.train import episode_policy, windows_at

SPEC = Spec(obs_dim=3, act_dim=2, total_steps=100, task="hopper-gravity-0.5")
SMALL = reag.smoke(reag.Config())
TASK = "hopper-gravity-0.5"


def network_and_params(config=SMALL, seed=0):
    net = reag._network(config, SPEC)
    state = reag.init(config, SPEC, jax.random.PRNGKey(seed))
    return net, state


def random_window(k: int, seed: int):
    rng = np.random.default_rng(seed)
    return (
        jnp.asarray(rng.normal(size=(2, k, SPEC.obs_dim)), jnp.float32),
        jnp.asarray(rng.uniform(-1, 1, (2, k, SPEC.act_dim)), jnp.float32),
        jnp.asarray(rng.normal(size=(2, k)), jnp.float32),
        jnp.asarray(np.tile(np.arange(k), (2, 1)) + 7, jnp.int32),
    )


def test_a_future_token_never_changes_an_earlier_prediction():
    net, state = network_and_params()
    k = SMALL.context_len
    obs, actions, rtg, t = random_window(k, 0)
    before = np.asarray(net.apply(state.dt_params, obs, actions, rtg, t))
    for j in range(k - 1):
        # change everything after step j's state token: a_j, and R, s, a (and t) of later steps
        o2, a2, r2, t2 = random_window(k, j + 1)
        changed_obs = obs.at[:, j + 1 :].set(o2[:, j + 1 :])
        changed_actions = actions.at[:, j:].set(a2[:, j:])
        changed_rtg = rtg.at[:, j + 1 :].set(r2[:, j + 1 :] * 5)
        changed_t = t.at[:, j + 1 :].set(t2[:, j + 1 :] + 3)
        after = np.asarray(net.apply(state.dt_params, changed_obs, changed_actions, changed_rtg, changed_t))
        np.testing.assert_allclose(after[:, : j + 1], before[:, : j + 1], rtol=1e-5, atol=1e-6)
        assert not np.allclose(after[:, j + 1 :], before[:, j + 1 :])  # later ones do see them
    # the prediction at step j depends on the return and state of step j itself
    after = np.asarray(net.apply(state.dt_params, obs, actions, rtg.at[:, 2].add(3.0), t))
    np.testing.assert_allclose(after[:, :2], before[:, :2], rtol=1e-5, atol=1e-6)
    assert not np.allclose(after[:, 2], before[:, 2])


def test_dropout_is_on_in_training_and_off_in_evaluation():
    net, state = network_and_params(dataclasses.replace(SMALL, dropout=0.5))
    obs, actions, rtg, t = random_window(SMALL.context_len, 0)
    a = net.apply(
        state.dt_params, obs, actions, rtg, t, deterministic=False, rngs={"dropout": jax.random.PRNGKey(1)}
    )
    b = net.apply(
        state.dt_params, obs, actions, rtg, t, deterministic=False, rngs={"dropout": jax.random.PRNGKey(2)}
    )
    assert not np.allclose(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(
        np.asarray(net.apply(state.dt_params, obs, actions, rtg, t)),
        np.asarray(net.apply(state.dt_params, obs, actions, rtg, t)),
    )


# three episodes: one that falls (terminal at row 2), one cut by a time limit (row 5), and the
# file's incomplete last one (rows 6-8, no flag)
TERMINALS = np.array([0, 0, 1, 0, 0, 0, 0, 0, 0], bool)
TIMEOUTS = np.array([0, 0, 0, 0, 0, 1, 0, 0, 0], bool)
REWARDS = np.array([1.0, 2.0, 3.0, 10.0, 20.0, 30.0, 100.0, 200.0, 300.0])


def test_episode_index_and_returns_to_go_stop_at_every_episode_end():
    last, timestep = reag_labels.episode_index(TERMINALS, TIMEOUTS)
    np.testing.assert_array_equal(last, [2, 2, 2, 5, 5, 5, 8, 8, 8])
    np.testing.assert_array_equal(timestep, [0, 1, 2, 0, 1, 2, 0, 1, 2])
    np.testing.assert_allclose(reag_labels.returns_to_go(REWARDS, last), [6, 5, 3, 60, 50, 30, 600, 500, 300])
    # a one-row episode, and a 1M-row file whose sums stay exact in float64
    last, timestep = reag_labels.episode_index(np.array([1, 0, 0], bool), np.array([0, 1, 0], bool))
    np.testing.assert_array_equal(last, [0, 1, 2])
    big = np.full(1_000_000, 4.1)
    ends = np.zeros(1_000_000, bool)
    ends[999::1000] = True
    last, _ = reag_labels.episode_index(ends, np.zeros_like(ends))
    rtg = reag_labels.returns_to_go(big, last)
    assert rtg[0] == pytest.approx(4100.0, rel=1e-9) and rtg[999] == pytest.approx(4.1, rel=1e-9)


def test_windows_never_cross_an_episode_end():
    last, timestep = reag_labels.episode_index(TERMINALS, TIMEOUTS)
    arrays = {
        "rewards": jnp.asarray(REWARDS),
        "timesteps": jnp.asarray(timestep),
        "episode_last": jnp.asarray(last),
    }
    window = windows_at(arrays, jnp.array([0, 1, 4, 7, 8]), 3)
    np.testing.assert_array_equal(
        np.asarray(window["mask"]), [[1, 1, 1], [1, 1, 0], [1, 1, 0], [1, 1, 0], [1, 0, 0]]
    )
    rewards = np.asarray(window["rewards"])
    np.testing.assert_array_equal(rewards[1], [2.0, 3.0, 3.0])  # padding repeats the last row
    np.testing.assert_array_equal(rewards[2], [20.0, 30.0, 30.0])  # not the next episode's 100
    np.testing.assert_array_equal(rewards[4], [300.0, 300.0, 300.0])  # the file's end
    # sampled windows: every real row belongs to the start's episode
    starts = jax.random.randint(jax.random.PRNGKey(0), (200,), 0, 9)
    sampled = windows_at(arrays, starts, 4)
    episode = np.asarray(last)[np.asarray(starts)]
    rows = np.asarray(starts)[:, None] + np.arange(4)
    real = np.asarray(sampled["mask"]).astype(bool)
    assert (rows[real] <= np.repeat(episode[:, None], 4, 1)[real]).all()
    assert real.sum() == sum(min(4, e - s + 1) for s, e in zip(np.asarray(starts), episode, strict=True))


def test_mean_variance_transport_recovers_the_target_mean_and_spread():
    rng = np.random.default_rng(0)
    n = 200_000
    x = rng.normal(size=n)
    mu_source, mu_target = 100.0 + 30.0 * x, 400.0 - 10.0 * x  # per-(s, a) values of each domain
    sigma_source, sigma_target = 50.0, 12.0
    g_source = mu_source + sigma_source * rng.normal(size=n)
    g_target = mu_target + sigma_target * rng.normal(size=n)
    # sigma_d as make_labels estimates it: the residual std over each dataset
    s_s, s_t = np.std(g_source - mu_source), np.std(g_target - mu_target)
    psi = reag_labels.transport("mv", g_source, mu_source, mu_target, s_s, s_t)
    residual = psi - mu_target
    assert abs(residual.mean()) < 0.2 and residual.std() == pytest.approx(sigma_target, rel=0.01)
    assert psi.mean() == pytest.approx(g_target.mean(), rel=0.005)
    assert psi.std() == pytest.approx(g_target.std(), rel=0.01)
    shifted = reag_labels.transport("mean_shift", g_source, mu_source, mu_target, s_s, s_t)
    assert shifted.mean() == pytest.approx(g_target.mean(), rel=0.005)
    assert (shifted - mu_target).std() == pytest.approx(sigma_source, rel=0.01)  # spread kept
    # global_mv: the whole return distributions, without critics
    globally = reag_labels.transport(
        "mv", g_source, g_source.mean(), g_target.mean(), g_source.std(), g_target.std()
    )
    assert globally.mean() == pytest.approx(g_target.mean(), rel=1e-6)
    assert globally.std() == pytest.approx(g_target.std(), rel=1e-6)


def test_a_discounted_value_is_read_as_the_return_over_the_steps_left():
    gamma, r = 0.99, 3.0
    h = np.array([1000.0, 500, 2, 1])
    truncated = r * (1 - gamma**h) / (1 - gamma)  # the value of r that stops at a terminal h steps on
    ends = np.ones(4, bool)
    np.testing.assert_allclose(reag_labels.as_return(truncated, h, ends, gamma), r * h, rtol=1e-10)
    bootstrapped = np.full(4, r / (1 - gamma))  # a time limit the critics never see
    np.testing.assert_allclose(reag_labels.as_return(bootstrapped, h, ~ends, gamma), r * h, rtol=1e-10)


def test_an_episode_that_ends_early_is_read_over_its_own_length():
    """A fall at step 300 is 300 steps of return from the start, not 1,000; a time-limited episode
    and the data's cut last one are read over the rows they have."""
    gamma, r = 0.99, 1.0
    terminals = np.zeros(1_450, bool)
    timeouts = np.zeros(1_450, bool)
    terminals[299] = True  # a fall: rows 0-299
    timeouts[1_299] = True  # a time limit: rows 300-1299
    last, _ = reag_labels.episode_index(terminals, timeouts)  # rows 1300-1449: cut by the data's end
    steps, ends = reag_labels.horizons(terminals, last)
    assert (steps[0], steps[299], steps[300], steps[1_300], steps[-1]) == (300, 1, 1_000, 150, 1)
    assert ends[:300].all() and not ends[300:].any()
    # critics that value each row exactly (a fall ends the value; a time limit does not)
    q = np.where(ends, r * (1 - gamma**steps) / (1 - gamma), r / (1 - gamma))
    labels = reag_labels.as_return(q, steps, ends, gamma)
    rtg = reag_labels.returns_to_go(np.full(1_450, r), last)
    np.testing.assert_allclose(labels, rtg, rtol=1e-9)
    assert labels[0] == pytest.approx(300.0)


def test_the_evaluation_context_is_the_last_steps_of_the_episode():
    config = dataclasses.replace(SMALL, context_len=3)
    _, state = network_and_params(config)
    state = state.replace(obs_mean=jnp.full(SPEC.obs_dim, 0.5), obs_std=jnp.full(SPEC.obs_dim, 2.0))
    net = reag._network(config, SPEC)
    rng = np.random.default_rng(1)
    n, target = 2, reag.evaluation_return(config, SPEC.task) * config.rtg_scale
    context = reag.episode_start(config, SPEC, state, jnp.zeros((n, SPEC.obs_dim)))
    history = {"obs": [], "act": [], "rtg": [], "t": []}
    rewards = np.zeros(n, np.float32)
    rtg = np.full(n, target)
    step = jax.jit(lambda c, o, r: reag.act_in_episode(config, SPEC, state, c, o, r))
    for t in range(7):
        obs = rng.normal(size=(n, SPEC.obs_dim)).astype(np.float32)
        rtg = rtg - rewards * config.rtg_scale if t else rtg
        context, actions = step(context, jnp.asarray(obs), jnp.asarray(rewards))
        history["obs"].append((obs - 0.5) / 2.0)
        history["rtg"].append(rtg)
        history["t"].append(np.full(n, t))
        # the same prediction from the last <= 3 steps given to the network directly
        window = slice(max(0, t - 2), t + 1)
        o = np.stack(history["obs"][window], 1)
        r = np.stack(history["rtg"][window], 1)
        ts = np.stack(history["t"][window], 1)
        a = np.stack(history["act"][window] + [np.zeros((n, SPEC.act_dim))], 1)[:, : o.shape[1]]
        expected = net.apply(
            state.dt_params, jnp.asarray(o), jnp.asarray(a, jnp.float32), jnp.asarray(r), jnp.asarray(ts)
        )
        np.testing.assert_allclose(np.asarray(actions), np.asarray(expected)[:, -1], rtol=1e-4, atol=1e-5)
        history["act"].append(np.asarray(actions))
        rewards = rng.uniform(0, 3, n).astype(np.float32)


def test_the_return_target_and_its_choices():
    from mobody.envs import get_task

    assert reag.evaluation_return(reag.Config(), TASK) == pytest.approx(get_task(TASK).ref_expert)
    assert reag.evaluation_return(reag.Config(return_target="corl"), TASK) == 3_600.0
    assert reag.evaluation_return(reag.Config(return_value=1234.0), TASK) == 1234.0
    with pytest.raises(Exception, match="CORL has no DT return target for ant"):
        reag.evaluation_return(reag.Config(return_target="corl"), "ant-gravity-0.5")
    with pytest.raises(Exception, match="dropout"):
        reag.Config(dropout=1.0)
    with pytest.raises(Exception, match="target_fraction"):
        reag.Config(target_fraction=0.001)
    assert reag.draws(reag.Config()) == {"windows": ("windows", 64, 20)}
    assert reag.draws(reag.Config(target_fraction=0.25)) == {
        "source_windows": ("source_windows", 48, 20),
        "target_windows": ("target_windows", 16, 20),
    }


def test_labels_only_train_the_models_their_transport_uses():
    identity = reag_labels._label_identity
    mv, glob = reag_labels.ReturnConfig(), reag_labels.ReturnConfig(transport="global_mv")
    assert identity(glob) == identity(dataclasses.replace(glob, source_critic_steps=5))
    assert identity(mv) != identity(dataclasses.replace(mv, source_critic_steps=5))
    assert identity(mv) == identity(dataclasses.replace(mv, dara_steps=5))


@pytest.mark.parametrize("transport", ["mv", "dara", "global_mv"])
def test_reag_runs_end_to_end(transport, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    out = tmp_path / transport
    argv = ["train", "--algo", "reag", "--task", TASK, "--preset", "smoke", "--out", str(out)]
    assert main(argv + ["--reag.returns.transport", transport]) == 0
    assert "final normalized score" in capsys.readouterr().out
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    trained = [line for line in lines if "action_loss" in line]
    assert trained and all(np.isfinite(line["action_loss"]) for line in trained)
    from mobody.envs import get_task

    assert trained[-1]["return_target"] == pytest.approx(get_task(TASK).ref_expert)
    saved = json.loads((out / "config.json").read_text())
    assert saved["algo_config"]["returns"]["transport"] == transport


def test_labels_of_a_smoke_dataset(tmp_path, monkeypatch):
    from mobody.data.pairs import training_pair

    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    datasets = training_pair(TASK, "smoke")
    source, target = datasets["source"], datasets["target"]
    labels, summary = reag_labels.make_labels(SMALL.returns, source, target)
    assert labels["source"]["rtg"].shape == (len(source),) and labels["target"]["rtg"].shape == (len(target),)
    assert {"sigma_source", "sigma_target", "q_units", "target_critic_holdout_bellman"} <= set(summary)
    assert summary["target_critic_steps"] <= SMALL.returns.target_critic_steps
    # the target's own returns are kept, the source's are moved by psi
    last, _ = reag_labels.episode_index(target.terminals, target.timeouts)
    np.testing.assert_allclose(
        np.asarray(labels["target"]["rtg"]), reag_labels.returns_to_go(target.rewards, last), rtol=1e-5
    )
    plain, _ = reag_labels.make_labels(dataclasses.replace(SMALL.returns, transport="none"), source, target)
    last, _ = reag_labels.episode_index(source.terminals, source.timeouts)
    np.testing.assert_allclose(
        np.asarray(plain["source"]["rtg"]), reag_labels.returns_to_go(source.rewards, last), rtol=1e-5
    )
    assert not np.allclose(np.asarray(plain["source"]["rtg"]), np.asarray(labels["source"]["rtg"]))


def test_episode_policy_of_a_stateless_algorithm_is_its_act():
    from mobody.algos import td3bc

    config = td3bc.Config(hidden_dims=(8, 8))
    state = td3bc.init(config, SPEC, jax.random.PRNGKey(0))
    policy = episode_policy(ALGORITHMS["td3bc"], config, SPEC)(state)
    obs = np.random.default_rng(0).normal(size=(4, SPEC.obs_dim)).astype(np.float32)
    policy.start(obs)
    np.testing.assert_allclose(
        policy(obs), np.asarray(td3bc.act(config, SPEC, state, jnp.asarray(obs))), rtol=1e-6
    )


def test_episode_length_is_the_tasks_unless_given():
    import dataclasses

    from mobody.algos import reag
    from mobody.algos.registry import ALGORITHMS

    config = reag.Config()
    assert config.returns.episode_len is None and reag.episode_length(config.returns) == 1000
    algo = ALGORITHMS["reag"]
    assert algo.for_task(config, "pen-broken-joint-hard").returns.episode_len == 200
    hopper = algo.for_task(config, "hopper-gravity-2.0")
    # the locomotion tasks resolve to the old default, so the labels' cache keys stay what they were
    assert hopper == dataclasses.replace(
        config, returns=dataclasses.replace(config.returns, episode_len=1000)
    )
    given = dataclasses.replace(config, returns=dataclasses.replace(config.returns, episode_len=300))
    assert algo.for_task(given, "door-broken-joint-easy") is given
    assert ALGORITHMS["td3bc"].for_task(ALGORITHMS["td3bc"].Config(), "pen-broken-joint-hard").alpha == 2.5
