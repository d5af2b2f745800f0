"""Every registered algorithm: losses against NumPy references, gradients reach every parameter."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody.algos import bosa, cql, dara, igdf, iql, lodada, mobody, mopo, otdf, reag, srpo, td3bc
from mobody.algos.base import Spec, concat
from mobody.algos.registry import ALGORITHMS
from mobody.train import buffers_from

SPEC = Spec(obs_dim=5, act_dim=2, total_steps=1000)
SMALL = {
    "td3bc": td3bc.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8),
    "iql": iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8),
    "dara": dara.Config(
        iql=iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8),
        classifier_hidden_dims=(16, 16),
        classifier_batch=8,
    ),
    "mobody": dataclasses.replace(
        mobody.smoke(mobody.Config()), source_batch=8, target_batch=8, model_batch=4
    ),
    # 8 real + 24 model rows (the model buffer is still empty here: its zero rows carry no gradient)
    "mopo": dataclasses.replace(mopo.smoke(mopo.Config()), batch_size=32, real_ratio=0.25),
    "bosa": dataclasses.replace(bosa.smoke(bosa.Config()), source_batch=8, target_batch=8),
    "srpo": dataclasses.replace(
        ALGORITHMS["srpo"].smoke(srpo.Config()),
        iql=iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8),
        discriminator_batch=8,
    ),
    "cql": dataclasses.replace(ALGORITHMS["cql"].smoke(cql.Config()), source_batch=8, target_batch=8),
    "reag": dataclasses.replace(reag.smoke(reag.Config()), batch_size=4),
    "igdf": dataclasses.replace(
        igdf.smoke(igdf.Config()), iql=iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8)
    ),
    "otdf": dataclasses.replace(
        otdf.smoke(otdf.Config()), iql=iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8)
    ),
    "lodada": dataclasses.replace(
        lodada.smoke(lodada.Config()), iql=iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8)
    ),
}
SCORED = ("igdf", "otdf", "lodada")
"""Algorithms whose source rows carry a per-row `score` (their `setup` adds it to the buffer)."""


def random_rows(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observations": jnp.asarray(rng.normal(size=(n, SPEC.obs_dim)), jnp.float32),
        "actions": jnp.asarray(rng.uniform(-0.9, 0.9, (n, SPEC.act_dim)), jnp.float32),
        "rewards": jnp.asarray(rng.normal(size=n), jnp.float32),
        "next_observations": jnp.asarray(rng.normal(size=(n, SPEC.obs_dim)), jnp.float32),
        "terminals": jnp.asarray(rng.random(n) < 0.2, jnp.float32),
    }


def random_windows(n: int, length: int, seed: int) -> dict:
    """`n` windows of `length` rows (a window draw), the last row of each padding."""
    rows = random_rows(n * length, seed)
    windows = {k: v.reshape(n, length, *v.shape[1:]) for k, v in rows.items()}
    rtg = jnp.asarray(np.random.default_rng(seed).normal(size=(n, length)), jnp.float32)
    timesteps = jnp.tile(jnp.arange(length, dtype=jnp.int32), (n, 1))
    mask = jnp.ones((n, length)).at[:, -1].set(0.0)
    return windows | {"rtg": rtg, "timesteps": timesteps, "mask": mask}


def batch_for(algo, config, seed=0) -> dict:
    batch = {}
    for i, (name, (_, size, *window)) in enumerate(algo.draws(config).items()):
        batch[name] = random_windows(size, window[0], seed + i) if window else random_rows(size, seed + i)
    if algo.NAME in SCORED:
        batch["source"]["score"] = jnp.linspace(-1.0, 0.0, batch["source"]["rewards"].shape[0])
    return batch


def test_expectile_loss_matches_numpy():
    diff = np.array([-2.0, -0.5, 0.0, 0.3, 1.5], np.float32)
    expected = np.mean(np.where(diff < 0, 0.3, 0.7) * diff**2)
    assert float(iql.expectile_loss(jnp.asarray(diff), 0.7)) == pytest.approx(expected, rel=1e-6)


def test_td3bc_actor_loss_uses_lambda_normalisation():
    config = SMALL["td3bc"]
    state = td3bc.init(config, SPEC, jax.random.PRNGKey(0))
    batch = batch_for(td3bc, config)
    rows = {k: jnp.concatenate([batch["source"][k], batch["target"][k]]) for k in batch["source"]}
    new_state, metrics = td3bc.update(config, SPEC, state, batch, jax.random.PRNGKey(1))
    # reference from the networks' outputs, combined in numpy; the actor step sees the updated critics
    actor, critic, _, _ = td3bc._nets(config, SPEC)
    critic_params = new_state.critic_params
    pi = np.asarray(actor.apply(state.actor_params, rows["observations"]))
    q = np.asarray(critic.apply(critic_params, rows["observations"], jnp.asarray(pi))).min(0)
    lam = 2.5 / np.abs(q).mean()
    bc = ((pi - np.asarray(rows["actions"])) ** 2).mean()
    assert float(metrics["actor_loss"]) == pytest.approx(-lam * q.mean() + 1.0 * bc, rel=1e-4, abs=1e-5)
    assert float(metrics["bc_loss"]) == pytest.approx(bc, rel=1e-5)


def test_td3bc_target_has_no_noise_or_target_actor_by_default():
    config = SMALL["td3bc"]
    state = td3bc.init(config, SPEC, jax.random.PRNGKey(0))
    rows = random_rows(8, 3)
    a = td3bc.td_target(config, SPEC, state, rows, jax.random.PRNGKey(1))
    b = td3bc.td_target(config, SPEC, state, rows, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # deterministic: no smoothing noise
    canonical = dataclasses.replace(config, canonical_td3=True)
    c = td3bc.td_target(canonical, SPEC, state, rows, jax.random.PRNGKey(1))
    d = td3bc.td_target(canonical, SPEC, state, rows, jax.random.PRNGKey(2))
    assert not np.allclose(np.asarray(c), np.asarray(d))
    # terminal rows do not bootstrap
    done = rows | {"terminals": jnp.ones(8)}
    np.testing.assert_allclose(
        np.asarray(td3bc.td_target(config, SPEC, state, done, None)), np.asarray(rows["rewards"])
    )


def test_dara_delta_r_sign_and_value():
    config = SMALL["dara"]
    # the (s,a,s') classifier is sure the transition is target-like, the (s,a) one is not
    sas_logits = jnp.array([[0.0, 3.0]])
    sa_logits = jnp.array([[0.0, 0.0]])
    delta = float(dara.delta_from_logits(config, sa_logits, sas_logits)[0])

    def log_softmax(x):
        x = np.asarray(x, np.float64)
        return x - np.log(np.exp(x).sum(-1, keepdims=True))

    lsas, lsa = log_softmax(sas_logits)[0], log_softmax(sa_logits)[0]
    expected = lsas[1] - lsa[1] - lsas[0] + lsa[0]
    assert delta == pytest.approx(expected, rel=1e-5) and delta > 0  # target-like source data gains
    # clipping at +-10
    assert float(dara.delta_from_logits(config, sa_logits, jnp.array([[0.0, 50.0]]))[0]) == pytest.approx(
        10.0
    )
    # the MOBODY copy's extra softmax shrinks |delta_r|
    mobody_form = dataclasses.replace(config, classifier="mobody")
    assert abs(float(dara.delta_from_logits(mobody_form, sa_logits, sas_logits)[0])) < abs(delta)


def test_dara_classifiers_never_learn_from_placeholder_next_observations():
    """Terminal target rows whose next observation is a placeholder (ODRL files) do not count."""
    config = SMALL["dara"]
    state = dara.init(config, SPEC, jax.random.PRNGKey(0))
    source, target = random_rows(8, 1), random_rows(8, 2)
    source["next_observation_missing"] = jnp.zeros(8)
    target["next_observation_missing"] = jnp.zeros(8).at[jnp.array([2, 5])].set(1.0)
    key = jax.random.PRNGKey(3)

    def after(target_rows):
        new, metrics = dara.classifier_step(config, state, source, target_rows, key)
        return float(metrics["classifier_loss"]), jax.tree.leaves((new.sa_params, new.sas_params))

    loss, params = after(target)
    placeholders = target | {"next_observations": target["next_observations"].at[2].set(1e3).at[5].set(-7.0)}
    other_loss, other_params = after(placeholders)
    assert other_loss == loss
    for a, b in zip(params, other_params, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a row that does count changes the step
    real = target | {"next_observations": target["next_observations"].at[3].set(1e3)}
    assert after(real)[0] != loss
    # buffers carry the dataset's flag
    buffers = buffers_from({"target": dataset_with_missing_next_observation()})
    np.testing.assert_array_equal(np.asarray(buffers["target"]["next_observation_missing"]), [0, 0, 1, 0, 0])


def dataset_with_missing_next_observation():
    from mobody.data.dataset import Dataset

    obs = np.arange(5 * SPEC.obs_dim, dtype=np.float32).reshape(5, SPEC.obs_dim)
    terminals = np.array([False, False, True, False, True])  # episodes: rows 0-2 and 3-4
    return Dataset(
        observations=obs[:5],
        actions=np.zeros((5, SPEC.act_dim), np.float32),
        rewards=np.zeros(5, np.float32),
        next_observations=obs[[1, 2, 2, 4, 4]],  # row 2's is the placeholder (its own observation)
        terminals=terminals,
        timeouts=np.zeros(5, bool),
        next_observation_missing=np.array([False, False, True, False, False]),
    )


@pytest.mark.parametrize("form", ["logits", "odrl_2025"])
def test_dara_classifier_cross_entropy(form):
    config = dataclasses.replace(SMALL["dara"], classifier=form)
    state = dara.init(config, SPEC, jax.random.PRNGKey(0))
    sa_net, sas_net, _ = dara._classifiers(config)
    rows = random_rows(6, 1)
    sa_in = jnp.concatenate([rows["observations"], rows["actions"]], -1)
    sas_in = jnp.concatenate([sa_in, rows["next_observations"]], -1)
    labels = jnp.array([0, 0, 0, 1, 1, 1])
    loss = float(dara.classifier_loss(config, state.sa_params, state.sas_params, sa_in, sas_in, labels))

    def ce(logits):
        x = np.asarray(logits, np.float64)
        if form == "odrl_2025":  # the module's softmax, then cross-entropy's own log-softmax
            x = np.exp(x) / np.exp(x).sum(-1, keepdims=True)
        logp = x - np.log(np.exp(x).sum(-1, keepdims=True))
        return -logp[np.arange(6), np.asarray(labels)].mean()

    expected = ce(sa_net.apply(state.sa_params, sa_in)) + ce(sas_net.apply(state.sas_params, sas_in))
    assert loss == pytest.approx(expected, rel=1e-5)


def test_dara_modifies_only_source_rewards():
    config = SMALL["dara"]
    state = dara.init(config, SPEC, jax.random.PRNGKey(0))
    batch = batch_for(dara, config)
    _, metrics = dara.update(config, SPEC, state, batch, jax.random.PRNGKey(1))
    assert np.isfinite(float(metrics["delta_r"])) and float(metrics["delta_r"]) != 0.0


def test_iql_actor_weights_are_clipped_exponential_advantages():
    config = SMALL["iql"]
    state = iql.init(config, SPEC, jax.random.PRNGKey(0))
    rows = random_rows(16, 2)
    advantage = jnp.linspace(-1.0, 3.0, 16)
    _, metrics = iql.actor_step(config, SPEC, state, rows, advantage)
    expected = np.minimum(np.exp(3.0 * np.asarray(advantage)), 100.0).mean()
    assert float(metrics["weight"]) == pytest.approx(expected, rel=1e-5)
    adroit = iql.for_task(config, "pen-broken-joint-easy")  # ODRL's config/adroit/iql: beta 0.5
    _, metrics = iql.actor_step(adroit, SPEC, state, rows, advantage)
    expected = np.minimum(np.exp(0.5 * np.asarray(advantage)), 100.0).mean()
    assert float(metrics["weight"]) == pytest.approx(expected, rel=1e-5)


def test_iql_temperature_is_the_tasks_unless_given():
    assert iql.Config().temperature is None
    assert iql.for_task(iql.Config(), "halfcheetah-gravity-5.0").temperature == 3.0
    assert iql.for_task(iql.Config(), "door-shrink-finger-hard").temperature == 0.5
    given = iql.Config(temperature=1.5)
    assert iql.for_task(given, "pen-broken-joint-easy") is given
    resolved = iql.for_task(iql.Config(), "pen-broken-joint-easy")
    assert iql.for_task(resolved, "halfcheetah-gravity-5.0") is resolved  # a resolved config stays
    # ODRL's DARA runs its IQL at 3.0 on Adroit too; SRPO shares DARA's backbone
    assert dara.Config().iql.temperature == srpo.Config().iql.temperature == 3.0


def with_model_rows(state, rows: int = 16):
    """A model-based state whose model buffer holds some rows (as after the first refresh: an
    empty buffer has nothing to sample)."""
    if not hasattr(state, "buffer"):
        return state
    from mobody import model_buffer

    filled = random_rows(rows, 99)
    return state.replace(buffer=model_buffer.insert(state.buffer, filled, jnp.ones(rows, bool)))


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_parameter_receives_a_gradient(name):
    algo, config = ALGORITHMS[name], SMALL[name]
    state = with_model_rows(algo.init(config, SPEC, jax.random.PRNGKey(0)))
    new_state, metrics = jax.jit(lambda s, b, k: algo.update(config, SPEC, s, b, k))(
        state, batch_for(algo, config), jax.random.PRNGKey(1)
    )
    assert all(np.isfinite(float(v)) for v in metrics.values())
    leaves = jax.tree_util.tree_leaves_with_path(state)
    new_leaves = dict(jax.tree_util.tree_leaves_with_path(new_state))
    params = [
        (jax.tree_util.keystr(p), leaf, new_leaves[p])
        for p, leaf in leaves
        if "_params" in jax.tree_util.keystr(p)
    ]
    assert params
    # IQL's MSE actor never trains the log-std head (top-level Dense_1; ODRL form); all else must move
    log_std_head = "actor_params['params']['Dense_1']"
    # an attention key bias adds the same amount to every score of a query: softmax ignores it
    key_bias = "['key']['bias']"
    exempt = (log_std_head, key_bias)
    unchanged = [p for p, old, new in params if np.allclose(old, new) and not any(e in p for e in exempt)]
    assert not unchanged, unchanged


def test_cql_conservative_term_matches_numpy():
    """weight * [T * mean_rows logsumexp_j((Q_j - log mu_j) / T) - mean Q(s, a_data)] per critic."""
    rng = np.random.default_rng(0)
    q_data = rng.normal(size=(2, 4))
    q_sampled = rng.normal(size=(2, 4, 6)) * 3
    log_density = rng.normal(size=(1, 4, 6))
    for weight, temperature in ((5.0, 1.0), (1.0, 0.5)):
        got = cql.conservative_term(
            jnp.asarray(q_data), jnp.asarray(q_sampled), jnp.asarray(log_density), weight, temperature
        )
        x = (q_sampled - log_density) / temperature
        lse = np.log(np.exp(x).sum(-1))
        expected = weight * (temperature * lse.mean(-1) - q_data.mean(-1))
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5)


def test_cql_over_kinds_is_offlinerl_kits_reduction():
    """OfflineRL-Kit: per (state, repeat) row, logsumexp over [pi(s), pi(s'), random], then the mean
    over all rows; our samples lie as [uniform R, pi(s) R, pi(s') R] per state."""
    rng = np.random.default_rng(1)
    batch, repeats, weight, temperature = 4, 5, 5.0, 0.7
    q_data = rng.normal(size=(2, batch))
    random, pi, pi_next = (rng.normal(size=(2, batch * repeats)) * 3 for _ in range(3))
    # theirs: (B * R, 3) per critic, rows b * R + r
    cat = np.stack([pi, pi_next, random], -1) / temperature
    lse = np.log(np.exp(cat).sum(-1)).mean(-1)
    expected = weight * temperature * lse - weight * q_data.mean(-1)
    ours = np.concatenate(
        [a.reshape(2, batch, repeats) for a in (random, pi, pi_next)], axis=-1
    )  # (C, B, 3R): uniform, pi(s), pi(s')
    got = cql.conservative_term(
        jnp.asarray(q_data),
        jnp.asarray(ours),
        jnp.zeros((1, batch, 3 * repeats)),
        weight,
        temperature,
        kinds=3,
    )
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5)
    over_samples = cql.conservative_term(
        jnp.asarray(q_data), jnp.asarray(ours), jnp.zeros((1, batch, 3 * repeats)), weight, temperature
    )
    assert np.all(np.asarray(over_samples) > np.asarray(got))  # 15 terms per logsumexp against 3
    # the option reaches the critic step
    state, rows = cql.init(SMALL["cql"], SPEC, jax.random.PRNGKey(0)), batch_for(cql, SMALL["cql"])
    losses = {
        form: float(
            cql.update(
                dataclasses.replace(SMALL["cql"], logsumexp=form), SPEC, state, rows, jax.random.PRNGKey(2)
            )[1]["conservative_loss"]
        )
        for form in ("over_samples", "over_kinds")
    }
    assert losses["over_samples"] > losses["over_kinds"]


def test_cql_samples_uniform_and_policy_actions_with_their_log_densities():
    config = SMALL["cql"]
    agent = cql._agent(config, SPEC)
    state = cql.init(config, SPEC, jax.random.PRNGKey(0))
    rows = random_rows(4, 0)
    actions, log_density = cql.sampled_actions(
        agent, state.actor_params, rows["observations"], rows["next_observations"], jax.random.PRNGKey(1), 3
    )
    assert actions.shape == (4, 9, SPEC.act_dim) and log_density.shape == (4, 9)
    assert np.all(np.abs(np.asarray(actions)) <= 1.0)
    # the uniform actions' density on [-1, 1]^|A| is 0.5^|A|
    np.testing.assert_allclose(np.asarray(log_density[:, :3]), SPEC.act_dim * np.log(0.5), rtol=1e-6)
    # the policy's actions carry log pi(a|s) of the sampling distribution (finite, not the uniform's)
    assert np.all(np.isfinite(np.asarray(log_density[:, 3:])))


def test_cql_penalises_out_of_distribution_actions():
    """The critic step lowers Q at sampled actions relative to the data's actions."""
    config = dataclasses.replace(SMALL["cql"], cql_weight=5.0)
    state = cql.init(config, SPEC, jax.random.PRNGKey(0))
    batch = batch_for(cql, config)
    step = jax.jit(lambda s, b, k: cql.update(config, SPEC, s, b, k))
    for i in range(30):
        state, metrics = step(state, batch, jax.random.PRNGKey(i))
    real = concat(batch["source"], batch["target"])
    agent = cql._agent(config, SPEC)
    q_data = agent.critic.apply(state.critic_params, real["observations"], real["actions"]).mean()
    uniform = jax.random.uniform(jax.random.PRNGKey(9), real["actions"].shape, minval=-1, maxval=1)
    q_random = agent.critic.apply(state.critic_params, real["observations"], uniform).mean()
    assert float(q_data) > float(q_random)
    assert float(metrics["conservative_loss"]) > 0 and np.isfinite(float(metrics["critic_loss"]))


def test_cql_single_domain_draws_all_rows_from_one_dataset():
    target_only = dataclasses.replace(SMALL["cql"], domain="target")
    assert cql.draws(target_only) == {"target": ("target", 16)}
    assert cql.draws(SMALL["cql"]) == {"source": ("source", 8), "target": ("target", 8)}
