"""IGDF, OTDF and LoDADA: their scores, filters and weights against NumPy references on small data."""

from __future__ import annotations

import dataclasses
import math
from itertools import permutations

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


# --- OTDF ---


def _ott_scores(x: np.ndarray, y: np.ndarray, epsilon: float, iterations: int):
    """The reference's computation (make_otdf_cost.py) with ott-jax's log-domain Sinkhorn."""
    ott = pytest.importorskip("ott")
    from ott.geometry import costs, pointcloud
    from ott.problems.linear import linear_problem
    from ott.solvers.linear import sinkhorn as ott_sinkhorn

    del ott
    geom = pointcloud.PointCloud(
        jnp.asarray(x), jnp.asarray(y), cost_fn=costs.Cosine(), scale_cost="max_cost", epsilon=epsilon
    )
    solver = ott_sinkhorn.Sinkhorn(
        threshold=1e-30, max_iterations=iterations, min_iterations=iterations, inner_iterations=1
    )
    out = solver(linear_problem.LinearProblem(geom))
    plan = geom.transport_from_potentials(out.f, out.g)
    return np.asarray(plan), -np.einsum("ij,ij->i", plan, np.asarray(costs.Cosine().all_pairs(x, y)))


@pytest.mark.parametrize("iterations", [1, 2, 100])
def test_sinkhorn_matches_ott_jax_and_meets_its_marginals(iterations):
    from mobody.optimal_transport import chunk_scores, cosine_cost, sinkhorn

    rng = np.random.default_rng(0)
    x = (rng.normal(size=(120, 9)) + 0.5).astype(np.float32)
    y = (rng.normal(size=(70, 9)) + 0.7).astype(np.float32)
    cost = np.asarray(cosine_cost(jnp.asarray(x), jnp.asarray(y)))
    norms = np.linalg.norm(x, axis=1)[:, None] * np.linalg.norm(y, axis=1)[None]
    np.testing.assert_allclose(cost, 1 - x @ y.T / (norms + 1e-8), atol=1e-6)
    scaled = cost / cost.max()
    epsilon = 0.05 * scaled.mean()
    plan = np.asarray(sinkhorn(jnp.asarray(scaled), jnp.asarray(epsilon), iterations))
    reference_plan, reference_scores = _ott_scores(x, y, float(epsilon), iterations)
    np.testing.assert_allclose(plan, reference_plan, rtol=2e-4, atol=1e-6 * plan.max())
    scores = np.asarray(chunk_scores(jnp.asarray(x), jnp.asarray(y), iterations, 0.05))
    np.testing.assert_allclose(scores, reference_scores, rtol=1e-4)
    np.testing.assert_allclose(scores, -(plan * cost).sum(1), rtol=1e-5)
    # the last update is f's: the rows meet a = 1/n exactly; the columns b = 1/m once converged
    np.testing.assert_allclose(plan.sum(1), np.full(120, 1 / 120), rtol=1e-5)
    if iterations == 100:
        np.testing.assert_allclose(plan.sum(0), np.full(70, 1 / 70), rtol=1e-4)
    assert plan.min() >= 0


def test_ot_scores_chunks_contiguously_and_per_row_mass_removes_the_chunk_size():
    from mobody.optimal_transport import OTConfig, chunk_scores, features, ot_scores

    source, target = dataset(25, 0), dataset(12, 1)
    reference = ot_scores(OTConfig(chunk_rows=10, iterations=20, chunk_mass="reference"), source, target)
    per_row = ot_scores(OTConfig(chunk_rows=10, iterations=20), source, target)
    x, y = features(source), jnp.asarray(features(target))
    assert x.shape == (25, 5 + 2 + 5) and reference.dtype == np.float32
    expected = np.concatenate(
        [np.asarray(chunk_scores(jnp.asarray(x[i : i + 10]), y, 20, 0.05)) for i in (0, 10, 20)]
    )
    np.testing.assert_allclose(reference, expected, rtol=1e-6)
    np.testing.assert_allclose(per_row, reference * np.repeat([10, 10, 5], [10, 10, 5]), rtol=1e-6)
    assert len(ot_scores(OTConfig(chunk_rows=5, iterations=3), source, target)) == 25  # no empty chunk


def test_otdf_normalises_filters_and_weighs_each_batch():
    from mobody.algos import otdf

    config = dataclasses.replace(otdf.smoke(otdf.Config()), iql=iql.Config(source_batch=128, target_batch=8))
    assert otdf.kept_rows(config) == 102  # floor(128 x 0.8)
    c = np.random.default_rng(6).normal(size=128).astype(np.float32) * 1e-4
    source = rows(128, 3) | {"score": jnp.asarray(c)}
    kept, weights = otdf.filter_and_weigh(config, source, rows(8, 5))
    c_hat = (c - c.max()) / (c.max() - c.min() + 1e-8)
    assert c_hat.min() == pytest.approx(-1.0, abs=1e-4) and c_hat.max() == 0.0
    order = np.argsort(-c_hat)[:102]
    np.testing.assert_allclose(
        np.asarray(kept["observations"][:102]), np.asarray(source["observations"])[order]
    )
    np.testing.assert_allclose(
        np.asarray(weights), np.concatenate([np.exp(c_hat[order]), np.ones(8)]), rtol=1e-5
    )
    assert np.all(np.asarray(otdf.normalised(jnp.zeros(4))) == 0.0)  # equal scores: no division by zero


@pytest.mark.parametrize("collapse", [False, True])
def test_actor_step_weighting_per_row_or_collapsed_matches_numpy(collapse):
    config = iql.Config(hidden_dims=(8,), temperature=3.0)
    state = iql.init(config, SPEC, jax.random.PRNGKey(0))
    batch = rows(6, 7)
    advantage = jnp.asarray(np.linspace(-1, 1, 6), jnp.float32)
    mean, _ = iql.actor_network(config, SPEC).apply(state.actor_params, batch["observations"])
    bc = ((np.tanh(np.asarray(mean)) - np.asarray(batch["actions"])) ** 2).sum(-1)
    w = np.minimum(np.exp(3.0 * np.asarray(advantage)), 100.0)
    _, metrics = iql.actor_step(config, SPEC, state, batch, advantage, collapse_weights=collapse)
    # the reference's [N] x [N, 1] product, averaged over [N, N]
    expected = (w[:, None] * bc[None, :]).mean() if collapse else (w * bc).mean()
    assert float(metrics["actor_loss"]) == pytest.approx(expected, rel=1e-5)


def test_decoder_only_likelihood_is_the_references_estimate():
    from mobody.cvae import CVAE, _normal_log_prob, importance_log_likelihood
    from mobody.target_cvae import TargetCVAEConfig, init_cvae

    cvae = init_cvae(TargetCVAEConfig(hidden_dim=16), 5, 2, jax.random.PRNGKey(0))
    module = CVAE(16, 4, 2, squash=True)
    r, key = rows(4, 8), jax.random.PRNGKey(3)
    obs, act = r["observations"], r["actions"]
    got = cvae.log_likelihood(obs, act, key, 10, latent_terms=False)
    mean, log_std = module.apply(cvae.params, obs, act, method=CVAE.encode)
    z = mean + jnp.exp(log_std) * jax.random.normal(key, (10, *mean.shape))
    decoded = np.stack([np.asarray(module.apply(cvae.params, obs, zl, method=CVAE.decode)) for zl in z])
    sigma = math.sqrt(0.5 / 4)
    log_px = (
        -0.5 * ((np.asarray(act) - decoded) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    ).sum(-1)
    expected = np.log(np.exp(log_px - log_px.max(0)).sum(0)) + log_px.max(0)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-4)
    full = importance_log_likelihood(module, cvae.params, obs, act, 0.5, key, 10)
    log_w = log_px + np.asarray(
        _normal_log_prob(z, 0.0, 0.0).sum(-1) - _normal_log_prob(z, mean, log_std).sum(-1)
    )
    np.testing.assert_allclose(np.asarray(full), np.log(np.exp(log_w).mean(0)), rtol=1e-4)
    np.testing.assert_allclose(
        np.asarray(cvae.log_likelihood(obs, act, key, 10)), np.asarray(full), rtol=1e-6
    )


def test_target_cvae_pretrains_on_target_rows():
    from mobody.target_cvae import TargetCVAEConfig, init_cvae, pretrain

    config = TargetCVAEConfig(hidden_dim=16, pretrain_steps=300, batch=16)
    cvae, summary = pretrain(config, dataset(64, 1), seed=0)
    assert summary["steps"] == 300 and np.isfinite(summary["cvae_loss"])
    r = rows(64, 1)  # the same rows as dataset(64, 1)
    before = init_cvae(config, 5, 2, jax.random.split(jax.random.PRNGKey(0))[0])
    key = jax.random.PRNGKey(0)
    after_ll = cvae.log_likelihood(r["observations"], r["actions"], key, 4).mean()
    before_ll = before.log_likelihood(r["observations"], r["actions"], key, 4).mean()
    assert float(after_ll) > float(before_ll)


# --- LoDADA ---


def test_lodada_divergence_tiers_and_weights_match_numpy():
    from mobody.algos import lodada
    from mobody.algos.lodada_filter import divergence, tier_keep

    D = np.array([1e-9, 0.2, 0.5, 0.9, 1.0])
    clipped = np.clip(D, 1e-6, 1 - 1e-6)
    p = 20 / (300 + 20)
    np.testing.assert_allclose(
        divergence(D, 300, 20, True), -np.log((1 - p) * clipped / (p * (1 - clipped))), rtol=1e-10
    )
    np.testing.assert_allclose(divergence(D, 300, 20, False), -np.log(clipped / (1 - clipped)), rtol=1e-10)
    # 7 valid clusters: floor(7/3) = 2 get 0.9, the next 2 get 0.8, the other 3 get 0.7
    ratios = tier_keep(np.array([5.0, 1.0, 3.0, 0.5, 9.0, 2.0, 4.0]), (0.9, 0.8, 0.7))
    np.testing.assert_allclose(ratios, [0.7, 0.9, 0.8, 0.9, 0.7, 0.8, 0.7])
    config = lodada.Config(divergence_weight=3.0)
    d = jnp.asarray([0.5, 2.0, -1.0, 1.0])
    d_hat = (np.asarray(d) - 2.0) / (2.0 - -1.0 + 1e-8)
    fixed = np.asarray(lodada.critic_weights(config, d, 2))
    np.testing.assert_allclose(fixed, np.concatenate([np.exp(-3.0 * (d_hat + 1)), [1, 1]]), rtol=1e-5)
    assert fixed[:4].max() == pytest.approx(1.0) and fixed[:4].min() == pytest.approx(
        math.exp(-3.0), rel=1e-5
    )
    reference = np.asarray(lodada.critic_weights(dataclasses.replace(config, weight_range="reference"), d, 2))
    np.testing.assert_allclose(reference[:4], np.exp(-3.0 * d_hat), rtol=1e-5)
    assert reference[:4].min() == pytest.approx(1.0)  # the reference's source rows weigh >= 1


def test_lodada_radius_and_nearest_centroid_match_numpy():
    from scipy.spatial.distance import cdist

    from mobody.algos.lodada_filter import nearest, radius_threshold

    rng = np.random.default_rng(0)
    points, labels = rng.normal(size=(30, 4)), np.arange(30) % 3
    labels[29] = 3  # a one-point cluster: radius 0
    radii = []
    for k in range(4):
        p = points[labels == k]
        radii.append(0.5 * max(np.linalg.norm(a - b) for a in p for b in p) if len(p) > 1 else 0.0)
    assert radius_threshold(points, labels, 4, 1.5) == pytest.approx(1.5 * np.mean(radii))
    centroids, queries = rng.normal(size=(4, 4)), rng.normal(size=(50, 4))
    index, distance = nearest(queries, centroids, block=7)
    distances = cdist(queries, centroids)
    np.testing.assert_array_equal(index, distances.argmin(1))
    np.testing.assert_allclose(distance, distances.min(1), rtol=1e-6)


def test_lodada_filter_keeps_each_clusters_tier_share_of_its_lowest_divergence_rows():
    from mobody.algos import lodada_filter

    config = lodada_filter.FilterConfig(
        clusters=3, kmeans_init=2, classifier_hidden_dims=(8,), classifier_epochs=3, diameter_threshold=5.0
    )
    source, target = dataset(300, 0), dataset(60, 1)
    kept, summary = lodada_filter.make_filter(config, source, target, seed=0)
    assert summary["valid_clusters"] == 3 and summary["outside_radius"] == 0  # delta 5: nothing drops
    index, d = kept["index"], kept["divergence"]
    assert np.all(np.diff(index) > 0) and len(d) == len(index) and np.all(np.isfinite(d))
    # the same clusters by hand: each keeps floor(n xi) rows, xi one of 0.9 / 0.8 / 0.7 per tier
    from sklearn.cluster import KMeans

    kmeans = KMeans(n_clusters=3, random_state=0, n_init=2).fit(target.next_observations.astype(np.float64))
    labels, _ = lodada_filter.nearest(source.next_observations, kmeans.cluster_centers_)
    sizes = np.bincount(labels, minlength=3)
    kept_per_cluster = np.bincount(labels[index], minlength=3)
    shares = [
        [math.floor(n * r) for n, r in zip(sizes, p, strict=True)] for p in permutations((0.9, 0.8, 0.7))
    ]
    assert list(kept_per_cluster) in shares  # one cluster per tier (floor(3 / 3) = 1)
    assert summary["kept_rows"] == len(index) and len(index) / len(source) == pytest.approx(0.8, abs=0.05)
