"""IGDF, OTDF and LoDADA: their scores, filters and weights against NumPy references on small data."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mobody.algos import igdf, iql
from mobody.algos.base import Spec
from mobody.data.dataset import Dataset
from mobody.errors import MobodyError
from mobody.nets import CriticEnsemble, critic_regression_step

SPEC = Spec(obs_dim=5, act_dim=2, total_steps=1000)


def rows(n: int, seed: int, obs_dim: int = 5, act_dim: int = 2) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observations": jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        "actions": jnp.asarray(rng.uniform(-0.9, 0.9, (n, act_dim)), jnp.float32),
        "rewards": jnp.asarray(rng.normal(size=n), jnp.float32),
        "next_observations": jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
        "terminals": jnp.zeros(n, jnp.float32),
    }


def dataset(n: int, seed: int, obs_dim: int = 5, act_dim: int = 2) -> Dataset:
    r = {k: np.asarray(v) for k, v in rows(n, seed, obs_dim, act_dim).items()}
    ends = (np.arange(n) % 20) == 19
    ends[-1] = True
    return Dataset(
        observations=r["observations"],
        actions=r["actions"],
        rewards=r["rewards"],
        next_observations=r["next_observations"],
        terminals=np.zeros(n, bool),
        timeouts=ends,
    )


def test_weighted_critic_regression_matches_numpy():
    critic = CriticEnsemble((8,), 2)
    r = rows(6, 0)
    params = critic.init(jax.random.PRNGKey(0), r["observations"], r["actions"])
    q = np.asarray(critic.apply(params, r["observations"], r["actions"]))
    y = np.arange(6, dtype=np.float32)
    w = np.linspace(0.5, 2.0, 6).astype(np.float32)
    import optax

    tx = optax.adam(1e-3)
    *_, loss, _ = critic_regression_step(
        critic, tx, params, tx.init(params), r["observations"], r["actions"], jnp.asarray(y), jnp.asarray(w)
    )
    assert float(loss) == pytest.approx((w * (q - y) ** 2).mean(1).sum(), rel=1e-5)
    *_, plain, _ = critic_regression_step(
        critic, tx, params, tx.init(params), r["observations"], r["actions"], jnp.asarray(y)
    )
    assert float(plain) == pytest.approx(((q - y) ** 2).mean(1).sum(), rel=1e-5)


# --- IGDF ---

IGDF = igdf.Config(
    iql=iql.Config(hidden_dims=(16, 16), source_batch=8, target_batch=8, temperature=3.0),
    encoder=igdf.EncoderConfig(hidden_dims=(16, 16), repr_dim=4, pretrain_steps=30, batch=8),
)


def test_igdf_contrastive_loss_and_score_match_numpy():
    encoders = igdf.init_encoders(IGDF.encoder, 5, 2, jax.random.PRNGKey(0))
    target, negatives = rows(4, 1), rows(3, 2)["next_observations"]
    phi, psi = (
        np.asarray(x)
        for x in encoders.embed(target["observations"], target["actions"], target["next_observations"])
    )
    _, psi_neg = (
        np.asarray(x) for x in encoders.embed(target["observations"][:3], target["actions"][:3], negatives)
    )
    logits = np.concatenate([(phi * psi).sum(-1, keepdims=True), phi @ psi_neg.T], -1)
    labels = np.zeros_like(logits)
    labels[:, 0] = 1.0
    bce = np.maximum(logits, 0) - logits * labels + np.log1p(np.exp(-np.abs(logits)))
    got = igdf.contrastive_loss(encoders, target, negatives)
    assert float(got) == pytest.approx(bce.mean(), rel=1e-5)
    cosine = (phi * psi).sum(-1) / (np.linalg.norm(phi, axis=-1) * np.linalg.norm(psi, axis=-1))
    np.testing.assert_allclose(
        np.asarray(
            igdf.scores(encoders, target["observations"], target["actions"], target["next_observations"])
        ),
        cosine,
        rtol=1e-5,
    )
    blocked = igdf.block_scores(encoders, target, block=3)  # blocks of 3 + 1 rows
    np.testing.assert_allclose(np.asarray(blocked), cosine, rtol=1e-5)


@pytest.mark.parametrize("weighting", ["per_row", "collapsed"])
def test_igdf_keeps_the_top_fraction_of_each_batch_and_weighs_it(weighting):
    config = dataclasses.replace(
        IGDF, iql=dataclasses.replace(IGDF.iql, source_batch=128), critic_weighting=weighting
    )
    assert igdf.kept_rows(config) == 96  # ODRL: floor(128 x 0.75)
    source = rows(128, 3) | {"score": jnp.asarray(np.random.default_rng(4).uniform(-1, 1, 128), jnp.float32)}
    target = rows(8, 5)
    kept, weights = igdf.filter_and_weigh(config, source, target)
    score = np.asarray(source["score"])
    expected_rows = np.asarray(source["observations"])[np.argsort(-score)[:96]]
    np.testing.assert_allclose(np.asarray(kept["observations"][:96]), expected_rows)
    np.testing.assert_allclose(np.asarray(kept["observations"][96:]), np.asarray(target["observations"]))
    expected = np.concatenate([np.exp(np.sort(score)[::-1][:96]), np.ones(8)])
    if weighting == "collapsed":  # the authors' [N, 1] x [N] broadcast: mean(w) on every row
        expected = np.full(104, expected.mean())
    np.testing.assert_allclose(np.asarray(weights), expected, rtol=1e-6)
    assert "score" not in kept


def test_igdf_refuses_a_fraction_that_keeps_nothing():
    with pytest.raises(MobodyError, match="keep_fraction"):
        dataclasses.replace(IGDF, keep_fraction=0.0)


def test_igdf_pretraining_lowers_the_loss_and_the_odrl_switch_skips_it():
    source, target = dataset(200, 0), dataset(60, 1)
    trained, summary = igdf.pretrain(IGDF.encoder, source, target, seed=0)
    assert summary["steps"] == 30 and np.isfinite(summary["contrastive_loss"])
    untrained, none = igdf.pretrain(
        igdf.encoder_config(dataclasses.replace(IGDF, odrl_skip_pretraining=True)), source, target, 0
    )
    assert none["steps"] == 0
    # the untrained encoders are the initialisation of the same seed: training moved them
    leaves = zip(jax.tree.leaves(trained.sa_params), jax.tree.leaves(untrained.sa_params), strict=True)
    assert any(not np.allclose(a, b) for a, b in leaves)
    r = {k: jnp.asarray(getattr(target, k)) for k in ("observations", "actions", "next_observations")}
    negatives = jnp.asarray(source.next_observations[:59])
    assert float(igdf.contrastive_loss(trained, r, negatives)) < float(
        igdf.contrastive_loss(untrained, r, negatives)
    )
