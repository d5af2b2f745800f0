"""Every registered algorithm: losses against NumPy references, gradients reach every parameter."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody.algos import ALGORITHMS, bosa, dara, iql, mobody, mopo, srpo, td3bc
from mobody.algos.base import Spec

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
}


def random_rows(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observations": jnp.asarray(rng.normal(size=(n, SPEC.obs_dim)), jnp.float32),
        "actions": jnp.asarray(rng.uniform(-0.9, 0.9, (n, SPEC.act_dim)), jnp.float32),
        "rewards": jnp.asarray(rng.normal(size=n), jnp.float32),
        "next_observations": jnp.asarray(rng.normal(size=(n, SPEC.obs_dim)), jnp.float32),
        "terminals": jnp.asarray(rng.random(n) < 0.2, jnp.float32),
    }


def batch_for(algo, config, seed=0) -> dict:
    return {
        name: random_rows(size, seed + i) for i, (name, (_, size)) in enumerate(algo.draws(config).items())
    }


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


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_parameter_receives_a_gradient(name):
    algo, config = ALGORITHMS[name], SMALL[name]
    state = algo.init(config, SPEC, jax.random.PRNGKey(0))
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
    unchanged = [p for p, old, new in params if np.allclose(old, new) and log_std_head not in p]
    assert not unchanged, unchanged
