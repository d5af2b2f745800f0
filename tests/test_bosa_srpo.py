"""BOSA and SRPO: each loss term against a NumPy reference, the masks and labels on hand-made
batches, the pretraining data rules, the cached CVAEs, scanned chunks equal the step-by-step loop."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mobody import cvae
from mobody.algos import bosa, iql, srpo, td3bc
from mobody.algos.protocol import untrained_models
from mobody.data.dataset import Dataset
from mobody.nets import CriticEnsemble, DeterministicActor
from mobody.train import buffers_from, make_chunk, make_step
from test_algos import SPEC, batch_for
from test_algos import random_rows as rows

TINY_CVAE = cvae.CVAEConfig(hidden_dim=16, ensemble=3, steps=30, source_batch=8, target_batch=8)
BOSA = bosa.Config(hidden_dims=(16, 16), cvae=TINY_CVAE, source_batch=8, target_batch=8)
SRPO = srpo.Config(
    iql=iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8),
    td3bc=td3bc.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8),
    discriminator_hidden_dims=(16, 16),
    discriminator_batch=8,
)


def dataset(n: int, seed: int, shift: float = 0.0) -> Dataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, SPEC.obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, SPEC.act_dim)).astype(np.float32)
    next_obs = (obs + 0.1 * act.sum(-1, keepdims=True) + shift).astype(np.float32)
    return Dataset(
        obs, act, rng.normal(size=n).astype(np.float32), next_obs, np.zeros(n, bool), np.zeros(n, bool)
    )


def normal_log_prob(x, mean, std):
    return -0.5 * ((x - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)


# --- BOSA's CVAEs ---


def test_kl_to_prior_matches_numpy():
    mean = np.array([[0.3, -1.2]], np.float32)
    log_std = np.array([[-0.5, 0.8]], np.float32)
    expected = -0.5 * (1 + 2 * log_std - mean**2 - np.exp(2 * log_std))
    np.testing.assert_allclose(cvae.kl_to_prior(jnp.asarray(mean), jnp.asarray(log_std)), expected, rtol=1e-6)


@pytest.mark.parametrize("samples", [pytest.param(1, marks=pytest.mark.slow), 4])
def test_importance_log_likelihood_matches_numpy(samples):
    module = cvae.policy_cvae(TINY_CVAE, SPEC.obs_dim, SPEC.act_dim)
    models = cvae.init_models(TINY_CVAE, SPEC.obs_dim, SPEC.act_dim, jax.random.PRNGKey(0))
    batch, key = rows(6, 1), jax.random.PRNGKey(2)
    obs, act = batch["observations"], batch["actions"]
    got = models.behaviour_log_likelihood(obs, act, key, samples)
    # the reference: the same latents, the densities written out
    mean, log_std = module.apply(models.policy, obs, act, method=cvae.CVAE.encode)
    mean, std = np.asarray(mean), np.exp(np.asarray(log_std))
    noise = np.asarray(jax.random.normal(key, (samples, *mean.shape)))
    z = mean + std * noise
    decoded = np.stack(
        [np.asarray(module.apply(models.policy, obs, zl, method=cvae.CVAE.decode)) for zl in z]
    )
    w = (
        normal_log_prob(np.asarray(act), decoded, math.sqrt(TINY_CVAE.kl_weight / 4)).sum(-1)
        + normal_log_prob(z, 0.0, 1.0).sum(-1)
        - normal_log_prob(z, mean, std).sum(-1)
    )
    expected = np.log(np.exp(w - w.max(0)).mean(0)) + w.max(0)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4, atol=1e-4)


def test_dynamics_log_likelihood_has_one_row_per_member_and_members_differ():
    models = cvae.init_models(TINY_CVAE, SPEC.obs_dim, SPEC.act_dim, jax.random.PRNGKey(0))
    batch = rows(7, 3)
    ll = models.dynamics_log_likelihood(
        batch["observations"], batch["actions"], batch["next_observations"], jax.random.PRNGKey(1)
    )
    assert ll.shape == (TINY_CVAE.ensemble, 7)
    assert not np.allclose(ll[0], ll[1])


def test_elbo_loss_is_reconstruction_plus_beta_kl():
    module = cvae.policy_cvae(TINY_CVAE, SPEC.obs_dim, SPEC.act_dim)
    models = cvae.init_models(TINY_CVAE, SPEC.obs_dim, SPEC.act_dim, jax.random.PRNGKey(0))
    batch = rows(6, 1)
    noise = jax.random.normal(jax.random.PRNGKey(4), (6, 2 * SPEC.act_dim))
    loss, parts = cvae.elbo_loss(module, models.policy, batch["observations"], batch["actions"], noise, 0.5)
    recon, mean, log_std = module.apply(models.policy, batch["observations"], batch["actions"], noise)
    assert np.all(np.abs(recon) <= 1.0)  # tanh decoder
    expected_recon = np.mean((np.asarray(recon) - np.asarray(batch["actions"])) ** 2)
    expected_kl = np.mean(np.asarray(cvae.kl_to_prior(mean, log_std)))
    assert float(parts["reconstruction"]) == pytest.approx(expected_recon, rel=1e-5)
    assert float(loss) == pytest.approx(expected_recon + 0.5 * expected_kl, rel=1e-5)


def test_encoder_log_std_is_clamped():
    module = cvae.policy_cvae(TINY_CVAE, SPEC.obs_dim, SPEC.act_dim)
    models = cvae.init_models(TINY_CVAE, SPEC.obs_dim, SPEC.act_dim, jax.random.PRNGKey(0))
    huge = jnp.full((3, SPEC.obs_dim), 1e4)
    _, log_std = module.apply(models.policy, huge, jnp.zeros((3, SPEC.act_dim)), method=cvae.CVAE.encode)
    assert float(log_std.min()) >= cvae.LOG_STD_MIN and float(log_std.max()) <= cvae.LOG_STD_MAX


@pytest.mark.slow  # BOSA's CVAE data modes; 100 s
def test_target_only_dynamics_cvae_ignores_the_source_and_mixed_uses_it():
    target = dataset(60, 0)
    source_a, source_b = dataset(200, 1), dataset(200, 2, shift=3.0)
    target_only = [cvae.pretrain(TINY_CVAE, s, target, seed=0)[0] for s in (source_a, source_b)]
    for a, b in zip(
        jax.tree.leaves(target_only[0].dynamics), jax.tree.leaves(target_only[1].dynamics), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(
        jax.tree.leaves(target_only[0].policy)[0], jax.tree.leaves(target_only[1].policy)[0]
    )
    mixed_config = dataclasses.replace(TINY_CVAE, dynamics_data="mixed")
    mixed = [cvae.pretrain(mixed_config, s, target, seed=0)[0] for s in (source_a, source_b)]
    assert not np.allclose(jax.tree.leaves(mixed[0].dynamics)[0], jax.tree.leaves(mixed[1].dynamics)[0])


def test_rows_without_a_real_next_observation_never_teach_the_dynamics_cvae():
    target = dataset(50, 0)
    missing = np.zeros(50, bool)
    missing[[3, 17]] = True
    target = dataclasses.replace(target, next_observation_missing=missing)
    data = cvae.pretrain_data(TINY_CVAE, dataset(100, 1), target)
    assert data["target_dynamics"]["observations"].shape[0] == 48
    assert data["target"]["observations"].shape[0] == 50  # the behaviour CVAE uses every row
    all_missing = dataclasses.replace(target, next_observation_missing=np.ones(50, bool))
    with pytest.raises(Exception, match="real next observation"):
        cvae.pretrain_data(TINY_CVAE, dataset(100, 1), all_missing)


@pytest.mark.slow  # the artifact round trip and keys are tested on the dynamics artifacts; 70 s
def test_cvae_artifact_round_trip_and_cache_key(tmp_path, monkeypatch):
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path))
    datasets = {"source": dataset(100, 1), "target": dataset(40, 0)}
    artifact = cvae.CVAEArtifact(TINY_CVAE, seed=0)
    trained = artifact.train(datasets)
    path = artifact.cache_path(datasets)
    artifact.save(path, trained)
    loaded = artifact.model(artifact.load(path))
    for a, b in zip(jax.tree.leaves(trained[0]), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree.structure(loaded) == jax.tree.structure(trained[0])
    assert cvae.CVAEArtifact(TINY_CVAE, seed=1).cache_path(datasets) != path
    assert cvae.CVAEArtifact(dataclasses.replace(TINY_CVAE, steps=31)).cache_path(datasets) != path


def test_odrl_pretrain_count_halves_the_pretraining():
    assert bosa.artifacts(BOSA)["cvaes"].config.steps == TINY_CVAE.steps
    odrl = dataclasses.replace(BOSA, odrl_pretrain_count=True)
    assert bosa.artifacts(odrl)["cvaes"].config.steps == TINY_CVAE.steps // 2


# --- BOSA's RL phase ---


class FixedLikelihood:
    """Stands in for the CVAEs: fixed per-member dynamics log-likelihoods."""

    def __init__(self, values):
        self.values = jnp.asarray(values, jnp.float32)

    def dynamics_log_likelihood(self, *args):
        return self.values


def test_dynamics_mask_keeps_rows_whose_worst_member_clears_the_threshold():
    # log 0.01 = -4.605: min over members [-3, -5, -4.7, -4.6]
    values = [[-1.0, -5.0, 0.0, -4.6], [-3.0, -1.0, -4.7, -1.0]]
    mask = bosa.dynamics_mask(BOSA, FixedLikelihood(values), rows(4, 0), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(mask), [1.0, 0.0, 0.0, 1.0])
    # a terminal row whose next observation is a placeholder never passes, however likely it looks
    batch = rows(4, 0) | {"next_observation_missing": jnp.asarray([0.0, 0.0, 0.0, 1.0])}
    mask = bosa.dynamics_mask(BOSA, FixedLikelihood(values), batch, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(mask), [1.0, 0.0, 0.0, 0.0])


def test_bosa_step_masks_rows_without_a_next_observation():
    """Through the sampled batch: the engine's buffers carry the flag, and the step's mask uses it."""
    state = bosa_state()
    batch = batch_for(bosa, BOSA)
    flagged = {
        name: batch[name] | {"next_observation_missing": jnp.ones(len(batch[name]["rewards"]))}
        for name in ("source", "target")
    }
    _, metrics = bosa.update(BOSA, SPEC, state, flagged, jax.random.PRNGKey(3))
    assert float(metrics["mask_ratio"]) == 0.0
    assert float(metrics["critic_td_loss"]) == 0.0


def bosa_state(seed: int = 0) -> bosa.State:
    state = bosa.init(BOSA, SPEC, jax.random.PRNGKey(seed))
    return bosa.attach(BOSA, SPEC, state, untrained_models(bosa, BOSA, SPEC, jax.random.PRNGKey(9)))


def test_bosa_critic_loss_matches_numpy():
    state = bosa_state()
    mixed, source = rows(10, 1), rows(4, 2)
    target_q = jnp.linspace(-1.0, 2.0, 10)
    mask = jnp.asarray([1, 0, 1, 1, 0, 1, 1, 1, 0, 1], jnp.float32)
    loss, (td, conservative, _) = bosa.critic_loss(
        BOSA, SPEC, state.critic_params, mixed, source, target_q, mask
    )
    critic = CriticEnsemble(BOSA.hidden_dims, 2)
    q = np.asarray(critic.apply(state.critic_params, mixed["observations"], mixed["actions"]))
    q_source = np.asarray(critic.apply(state.critic_params, source["observations"], source["actions"]))
    expected_td = sum(np.mean(0.5 * np.asarray(mask) * (q[i] - np.asarray(target_q)) ** 2) for i in range(2))
    expected = expected_td + 0.1 * (q_source[0].mean() + q_source[1].mean())
    assert float(td) == pytest.approx(expected_td, rel=1e-5)
    assert float(conservative) == pytest.approx(q_source[0].mean() + q_source[1].mean(), rel=1e-5, abs=1e-6)
    assert float(loss) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("bug", [False, True])
def test_bosa_bootstrap_and_the_odrl_inverted_done(bug):
    config = dataclasses.replace(BOSA, odrl_done_bug=bug, policy_noise=0.0)
    state = bosa_state()
    batch = rows(6, 3) | {"terminals": jnp.asarray([1, 0, 0, 1, 0, 0], jnp.float32)}
    y = bosa.td_target(config, SPEC, state, batch, jax.random.PRNGKey(0))
    actor, critic = DeterministicActor(BOSA.hidden_dims, SPEC.act_dim), CriticEnsemble(BOSA.hidden_dims, 2)
    next_a = actor.apply(state.target_actor_params, batch["next_observations"])
    next_q = np.asarray(critic.apply(state.target_critic_params, batch["next_observations"], next_a).min(0))
    terminals = np.asarray(batch["terminals"])
    bootstrap = terminals if bug else 1 - terminals
    np.testing.assert_allclose(
        y, np.asarray(batch["rewards"]) + 0.99 * bootstrap * next_q, rtol=1e-5, atol=1e-6
    )


def test_bosa_actor_loss_matches_numpy():
    state = bosa_state()
    obs, key = rows(8, 4)["observations"], jax.random.PRNGKey(3)
    loss, neg_log = bosa.actor_loss(
        BOSA, SPEC, state.actor_params, state.critic_params, state.cvaes, obs, key
    )
    actor, critic = DeterministicActor(BOSA.hidden_dims, SPEC.act_dim), CriticEnsemble(BOSA.hidden_dims, 2)
    pi = actor.apply(state.actor_params, obs)
    q1 = np.asarray(critic.apply(state.critic_params, obs, pi)[0])
    log_beta = np.asarray(state.cvaes.behaviour_log_likelihood(obs, pi, key))
    expected = -q1.mean() / np.abs(q1).mean() + 0.1 * (-log_beta).mean()
    assert float(neg_log) == pytest.approx(-log_beta.mean(), rel=1e-5)
    assert float(loss) == pytest.approx(expected, rel=1e-4)


@pytest.mark.slow  # BOSA's delayed actor schedule; 70 s
def test_bosa_actor_and_targets_move_only_on_actor_steps():
    state = bosa_state()
    step = jax.jit(lambda s, b, k: bosa.update(BOSA, SPEC, s, b, k))
    first, _ = step(state, batch_for(bosa, BOSA, 0), jax.random.PRNGKey(1))
    second, _ = step(first, batch_for(bosa, BOSA, 5), jax.random.PRNGKey(2))

    def moved(a, b, field):
        return not all(
            np.allclose(x, y)
            for x, y in zip(
                jax.tree.leaves(getattr(a, field)), jax.tree.leaves(getattr(b, field)), strict=True
            )
        )

    for field in ("actor_params", "target_actor_params", "target_critic_params", "critic_params"):
        assert moved(state, first, field), field  # step 0 is an actor step
    assert moved(first, second, "critic_params")
    for field in ("actor_params", "target_actor_params", "target_critic_params"):
        assert not moved(first, second, field), field  # step 1 is not
    for a, b in zip(jax.tree.leaves(state.cvaes), jax.tree.leaves(second.cvaes), strict=True):
        np.testing.assert_array_equal(a, b)  # the pretrained CVAEs are frozen


# --- SRPO ---


def test_value_labels_are_a_median_split():
    values = jnp.asarray([3.0, 1.0, 2.0, 0.0, 5.0, -1.0])
    np.testing.assert_array_equal(srpo.value_labels(SRPO, values), [1, 0, 1, 0, 1, 0])
    quarter = dataclasses.replace(SRPO, low_value_fraction=0.34)
    np.testing.assert_array_equal(srpo.value_labels(quarter, values), [1, 1, 1, 0, 1, 0])


def test_discriminator_loss_is_bce_on_each_half():
    state = srpo.init(SRPO, SPEC, jax.random.PRNGKey(0))
    obs = rows(6, 1)["observations"]
    labels = jnp.asarray([1, 0, 1, 0, 1, 0], jnp.float32)
    logit = np.asarray(srpo.logits(SRPO, state.discriminator_params, obs))
    p = 1 / (1 + np.exp(-logit))
    expected = -np.log(1 - p[1::2]).mean() - np.log(p[0::2]).mean()
    loss = srpo.discriminator_loss(SRPO, state.discriminator_params, obs, labels)
    assert float(loss) == pytest.approx(expected, rel=1e-5)


def test_bonus_forms():
    logit = jnp.asarray([-5.0, -0.5, 0.05, 1.0, 30.0])
    np.testing.assert_allclose(
        srpo.bonus_from_logits(SRPO, logit), 0.1 * np.clip(np.asarray(logit), -2.3, 2.3), rtol=1e-6
    )
    code = dataclasses.replace(SRPO, bonus_form="srpo_code")
    np.testing.assert_allclose(
        srpo.bonus_from_logits(code, logit), 0.1 * np.log(np.clip(np.asarray(logit), 0.1, 10.0)), rtol=1e-6
    )


@pytest.mark.parametrize("backbone", ["iql", "td3bc"])
def test_state_values_use_the_policy_action_of_the_same_states(backbone):
    config = dataclasses.replace(SRPO, backbone=backbone)
    state = srpo.init(config, SPEC, jax.random.PRNGKey(0))
    obs = rows(5, 2)["observations"]
    module = srpo.BACKBONES[backbone]
    sub = getattr(config, backbone)
    actions = module.act(sub, SPEC, state.backbone, obs)
    expected = CriticEnsemble(sub.hidden_dims, 2).apply(state.backbone.critic_params, obs, actions).min(0)
    np.testing.assert_allclose(srpo.state_values(config, SPEC, state.backbone, obs), expected, rtol=1e-6)


@pytest.mark.parametrize("states", ["batch", "separate_draw"])
@pytest.mark.parametrize("backbone", ["iql", "td3bc"])
def test_srpo_step_in_the_official_order(backbone, states):
    """The bonus from D before its update, then the backbone, then D on labels from the updated
    critics at the actions of the policy before its step (the official code's order)."""
    config = dataclasses.replace(SRPO, backbone=backbone, discriminator_states=states)
    state = srpo.init(config, SPEC, jax.random.PRNGKey(0))
    batch, key = batch_for(srpo, config), jax.random.PRNGKey(1)
    assert ("discriminator_source" in batch) == (states == "separate_draw")
    new_state, metrics = srpo.update(config, SPEC, state, batch, key)

    def bonus(name):  # lambda clip(logit, -2.3, 2.3) of D as it was before the step
        return 0.1 * jnp.clip(
            srpo.logits(config, state.discriminator_params, batch[name]["observations"]), -2.3, 2.3
        )

    augmented = {
        name: batch[name] | {"rewards": batch[name]["rewards"] + bonus(name)} for name in ("source", "target")
    }
    module, sub = srpo.BACKBONES[backbone], getattr(config, backbone)
    expected, _ = module.update(sub, SPEC, state.backbone, augmented, key)
    for a, b in zip(jax.tree.leaves(new_state.backbone), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert float(metrics["bonus_source"]) == pytest.approx(float(bonus("source").mean()), rel=1e-5)
    # D's step, by hand: its states, labels from the new critics and the old policy's actions
    prefix = "" if states == "batch" else "discriminator_"
    obs = jnp.concatenate(
        [batch[prefix + "source"]["observations"], batch[prefix + "target"]["observations"]]
    )
    actions = module.act(sub, SPEC, state.backbone, obs)
    values = CriticEnsemble(sub.hidden_dims, 2).apply(expected.critic_params, obs, actions).min(0)
    labels = srpo.value_labels(config, values)
    loss, grads = jax.value_and_grad(lambda p: srpo.discriminator_loss(config, p, obs, labels))(
        state.discriminator_params
    )
    assert float(metrics["discriminator_loss"]) == pytest.approx(float(loss), rel=1e-5)
    tx = optax.adam(config.discriminator_lr)
    updates, _ = tx.update(grads, state.discriminator_opt, state.discriminator_params)
    wanted = optax.apply_updates(state.discriminator_params, updates)
    for a, b in zip(jax.tree.leaves(new_state.discriminator_params), jax.tree.leaves(wanted), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    moved = jax.tree.leaves(
        jax.tree.map(
            lambda a, b: float(jnp.abs(a - b).max()),
            new_state.discriminator_params,
            state.discriminator_params,
        )
    )
    assert max(moved) > 0.0


# --- both ---


@pytest.mark.slow  # chunk = steps is test_train's and test_mobody's; BOSA's, SRPO's losses have tests
@pytest.mark.parametrize("name", ["bosa", "srpo"])
def test_scanned_chunk_equals_step_by_step(name):
    algo, config = {"bosa": (bosa, BOSA), "srpo": (srpo, SRPO)}[name]
    datasets = {"source": dataset(300, 1), "target": dataset(60, 0)}
    buffers = buffers_from(datasets)
    models = untrained_models(algo, config, SPEC, jax.random.PRNGKey(9))
    from mobody.algos.registry import ALGORITHMS

    registered = ALGORITHMS[name]
    state = registered.attach(config, SPEC, algo.init(config, SPEC, jax.random.PRNGKey(0)), models)
    key = jax.random.PRNGKey(5)
    chunked, _ = make_chunk(registered, config, SPEC, 4)(state, buffers, models, key)
    step = jax.jit(make_step(registered, config, SPEC))
    looped = state
    for step_key in jax.random.split(key, 4):
        looped, _ = step(looped, buffers, step_key)
    for a, b in zip(jax.tree.leaves(chunked), jax.tree.leaves(looped), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_bad_settings_are_refused():
    with pytest.raises(Exception, match="low_value_fraction"):
        srpo.Config(low_value_fraction=1.0)
    with pytest.raises(Exception, match="dynamics_threshold"):
        bosa.Config(dynamics_threshold=0.0)
    with pytest.raises(Exception, match="dynamics_data"):
        cvae.CVAEConfig(dynamics_data="source")
