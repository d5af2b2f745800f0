"""LoDADA's source filter (the `filter` artifact of `mobody.algos.lodada`; spec `newer-methods.md`
§3.3): clusters of the target next states, a domain classifier per cluster, and the source rows
kept with their divergence. Computed once per config, datasets and seed, cached.

1. KMeans (scikit-learn, `KMeans(K, random_state=0, n_init=10)`) on the target s'.
2. r_k = half the largest pairwise distance of cluster k's target s'; threshold = delta mean_k r_k.
   Each source row goes to the cluster of its nearest centroid (by s'); farther than the
   threshold, it is dropped.
3. Clusters with fewer than 2 source or 2 target rows are skipped (their source rows dropped).
   Each other cluster's classifier D(s, a) (label 1 target; input noise N(0, sigma^2) in training;
   (|S| + |A|) -> 256 -> 256 -> 1, sigmoid) trains on a 70/30 split of each domain
   (`train_test_split(test_size=0.3, random_state=42)`), each epoch on a class-balanced draw with
   replacement of m = min(source, target training rows) rows per domain, minibatches of 32, BCE,
   Adam 1e-3; early stopping on the validation BCE (improvement > 1e-4, patience 15, at most 100
   epochs), the best parameters restored.
4. d = -log[(1 - p) D / (p (1 - D))] per source row of a valid cluster, D clipped to
   [1e-6, 1 - 1e-6], p = N_tgt,k / (N_src,k + N_tgt,k) (`prior_correction`; off: d = -log D/(1-D)).
5. Clusters sorted by their mean d: the first third keep 90% of their source rows, the next
   third 80%, the rest 70%, each the rows of smallest d.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mobody.artifacts import Progress
from mobody.checks import Checked
from mobody.data.dataset import Dataset
from mobody.errors import MobodyError
from mobody.model_files import pair_model_path, read_model, write_model
from mobody.nets import MLP, adam_step

CACHE_FORMAT = 1
"""Part of the filter's cache key: bump when a code change alters what it keeps."""


@dataclasses.dataclass(frozen=True)
class FilterConfig(Checked):
    clusters: int = 50
    """K: KMeans clusters of the target next states."""
    kmeans_init: int = 10
    """KMeans restarts (scikit-learn n_init)."""
    diameter_threshold: float = 1.5
    """delta: source rows farther than delta x the mean cluster radius from their centroid drop."""
    keep_ratios: tuple[float, ...] = (0.9, 0.8, 0.7)
    """xi_1, xi_2, xi_3: source rows kept in the clusters of the lowest, middle, highest third of
    divergence."""
    prior_correction: bool = True
    """Multiply D/(1-D) by N_src,k / N_tgt,k as the reference does (its classifier trains on
    balanced draws, so this adds a per-cluster constant to d; off: d = -log D/(1-D))."""
    classifier_hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden widths of each cluster's classifier."""
    classifier_noise_std: float = 1.0
    """sigma: Gaussian noise on the classifier inputs in training."""
    classifier_lr: float = 1e-3
    """Adam learning rate of the classifiers."""
    classifier_epochs: int = 100
    """Epochs per classifier at most."""
    classifier_patience: int = 15
    """Epochs without a validation improvement before a classifier stops."""
    classifier_batch: int = 32
    """Rows per classifier minibatch."""
    validation_fraction: float = 0.3
    """Share of each domain's rows of a cluster held out for early stopping."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.keep_ratios) != 3 or not all(0 < r <= 1 for r in self.keep_ratios):
            raise MobodyError(f"lodada keep_ratios must be three shares in (0, 1], not {self.keep_ratios}")
        if not 0 < self.validation_fraction < 1:
            raise MobodyError("lodada validation_fraction must be in (0, 1)")


# --- the classifiers ---


def _classifier(config: FilterConfig) -> MLP:
    return MLP(config.classifier_hidden_dims, output_dim=1)


def bce(probabilities: jax.Array, labels: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """-mean[y log(p + 1e-8) + (1 - y) log(1 - p + 1e-8)] (the reference's form), over `mask`."""
    per_row = -(labels * jnp.log(probabilities + 1e-8) + (1 - labels) * jnp.log(1 - probabilities + 1e-8))
    if mask is None:
        return per_row.mean()
    return (per_row * mask).sum() / jnp.maximum(mask.sum(), 1.0)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _epoch(config: FilterConfig, m: int, params, opt, source: jax.Array, target: jax.Array, key: jax.Array):
    """One epoch: m rows with replacement of each domain, shuffled, minibatches (the last padded)."""
    net, tx = _classifier(config), optax.adam(config.classifier_lr)
    source_key, target_key, order_key, noise_key = jax.random.split(key, 4)
    x = jnp.concatenate(
        [
            source[jax.random.randint(source_key, (m,), 0, source.shape[0])],
            target[jax.random.randint(target_key, (m,), 0, target.shape[0])],
        ]
    )
    y = jnp.concatenate([jnp.zeros(m), jnp.ones(m)])
    batches = math.ceil(2 * m / config.classifier_batch)
    order = jax.random.permutation(order_key, 2 * m)
    order = jnp.concatenate([order, jnp.zeros(batches * config.classifier_batch - 2 * m, order.dtype)])
    mask = (jnp.arange(batches * config.classifier_batch) < 2 * m).astype(jnp.float32)
    shape = (batches, config.classifier_batch)

    def step(carry, inputs):
        params, opt = carry
        index, row_mask, k = inputs
        noisy = x[index] + config.classifier_noise_std * jax.random.normal(k, x[index].shape)

        def loss_fn(p):
            return bce(jax.nn.sigmoid(net.apply(p, noisy)[:, 0]), y[index], row_mask)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        params, opt = adam_step(tx, grads, opt, params)
        return (params, opt), loss

    keys = jax.random.split(noise_key, batches)
    (params, opt), _ = jax.lax.scan(step, (params, opt), (order.reshape(shape), mask.reshape(shape), keys))
    return params, opt


@functools.partial(jax.jit, static_argnums=0)
def _probabilities(config: FilterConfig, params, x: jax.Array) -> jax.Array:
    return jax.nn.sigmoid(_classifier(config).apply(params, x)[:, 0])


def train_classifier(config: FilterConfig, source: np.ndarray, target: np.ndarray, key: jax.Array):
    """One cluster's classifier (label 1 target) with early stopping: the best parameters."""
    from sklearn.model_selection import train_test_split

    source_train, source_val = train_test_split(source, test_size=config.validation_fraction, random_state=42)
    target_train, target_val = train_test_split(target, test_size=config.validation_fraction, random_state=42)
    val_x = jnp.asarray(np.concatenate([source_val, target_val]))
    val_y = jnp.concatenate([jnp.zeros(len(source_val)), jnp.ones(len(target_val))])
    m = min(len(source_train), len(target_train))
    init_key, train_key = jax.random.split(key)
    params = _classifier(config).init(init_key, jnp.zeros((1, source.shape[1])))
    opt = optax.adam(config.classifier_lr).init(params)
    source_train, target_train = jnp.asarray(source_train), jnp.asarray(target_train)
    best, best_loss, waited = params, math.inf, 0
    for epoch in range(config.classifier_epochs):
        params, opt = _epoch(
            config, m, params, opt, source_train, target_train, jax.random.fold_in(train_key, epoch)
        )
        loss = float(bce(_probabilities(config, params, val_x), val_y))
        if loss < best_loss - 1e-4:
            best, best_loss, waited = params, loss, 0
        else:
            waited += 1
            if waited >= config.classifier_patience:
                break
    return best


# --- the filter ---


def divergence(probabilities: np.ndarray, n_source: int, n_target: int, prior_correction: bool) -> np.ndarray:
    """d = -log[(1 - p) D / (p (1 - D))], D clipped to [1e-6, 1 - 1e-6], p = N_tgt / (N_src + N_tgt)."""
    d = np.clip(np.asarray(probabilities, np.float64), 1e-6, 1 - 1e-6)
    log_ratio = np.log(d) - np.log1p(-d)
    if prior_correction:
        p = n_target / (n_source + n_target)
        log_ratio = log_ratio + np.log1p(-p) - np.log(p)
    return -log_ratio


def tier_keep(cluster_divergence: np.ndarray, keep_ratios: tuple[float, ...]) -> np.ndarray:
    """The keep ratio of each valid cluster: sorted by divergence, the first floor(n/3) xi_1, the
    next floor(n/3) xi_2, the rest xi_3."""
    order = np.argsort(cluster_divergence, kind="stable")
    third = len(order) // 3
    ratios = np.full(len(order), keep_ratios[2])
    ratios[order[:third]] = keep_ratios[0]
    ratios[order[third : 2 * third]] = keep_ratios[1]
    return ratios


def radius_threshold(points: np.ndarray, labels: np.ndarray, clusters: int, delta: float) -> float:
    """delta x the mean over clusters of half the largest pairwise distance (0 for one point)."""
    from scipy.spatial.distance import pdist

    radii = [
        0.5 * pdist(points[labels == k]).max() if (labels == k).sum() > 1 else 0.0 for k in range(clusters)
    ]
    return delta * float(np.mean(radii))


def nearest(points: np.ndarray, centroids: np.ndarray, block: int = 100_000) -> tuple[np.ndarray, np.ndarray]:
    """(index of the nearest centroid, its Euclidean distance) per point, in blocks."""
    index, distance = [], []
    for i in range(0, len(points), block):
        p = points[i : i + block].astype(np.float64)
        d2 = (p**2).sum(1)[:, None] - 2 * p @ centroids.T + (centroids**2).sum(1)[None]
        index.append(d2.argmin(1))
        distance.append(np.sqrt(np.maximum(d2.min(1), 0.0)))
    return np.concatenate(index), np.concatenate(distance)


def make_filter(
    config: FilterConfig, source: Dataset, target: Dataset, seed: int, progress: Progress | None = None
) -> tuple[dict, dict]:
    """({"index": kept source rows (int32, ascending), "divergence": their d (float32)}, summary)."""
    from sklearn.cluster import KMeans

    check_data(config, source, target)
    target_next = np.asarray(target.next_observations, np.float64)
    kmeans = KMeans(n_clusters=config.clusters, random_state=0, n_init=config.kmeans_init)
    target_labels = kmeans.fit_predict(target_next)
    centroids = kmeans.cluster_centers_
    threshold = radius_threshold(target_next, target_labels, config.clusters, config.diameter_threshold)
    source_labels, distance = nearest(np.asarray(source.next_observations), centroids)
    inside = distance <= threshold
    z_source = np.concatenate([source.observations, source.actions], 1).astype(np.float32)
    z_target = np.concatenate([target.observations, target.actions], 1).astype(np.float32)
    rows, scores, means = [], [], []
    key = jax.random.PRNGKey(seed)
    for k in range(config.clusters):
        members = np.flatnonzero(inside & (source_labels == k))
        target_members = np.flatnonzero(target_labels == k)
        if len(members) < 2 or len(target_members) < 2:
            continue
        params = train_classifier(
            config, z_source[members], z_target[target_members], jax.random.fold_in(key, k)
        )
        probabilities = np.asarray(_probabilities(config, params, jnp.asarray(z_source[members])))
        d = divergence(probabilities, len(members), len(target_members), config.prior_correction)
        rows.append(members)
        scores.append(d)
        means.append(d.mean())
        if progress is not None:
            line = f"cluster {k + 1}/{config.clusters}: {len(members)} source rows, mean d {d.mean():.3g}"
            progress({"phase": "LoDADA classifiers", "epoch": k + 1, "grad_steps": k + 1, "summary": line})
    kept_index, kept_scores = [], []
    for members, d, ratio in zip(rows, scores, tier_keep(np.asarray(means), config.keep_ratios), strict=True):
        keep = np.argsort(d, kind="stable")[: math.floor(len(members) * ratio + 1e-9)]
        kept_index.append(members[keep])
        kept_scores.append(d[keep])
    if not kept_index or sum(len(i) for i in kept_index) == 0:
        raise MobodyError("LoDADA's filter kept no source row (no cluster holds 2 source and 2 target rows)")
    index = np.concatenate(kept_index)
    order = np.argsort(index)
    summary = {
        "source_rows": len(source),
        "kept_rows": int(len(index)),
        "outside_radius": int((~inside).sum()),
        "valid_clusters": len(rows),
        "threshold": threshold,
    }
    kept = {"index": index[order].astype(np.int32), "divergence": np.concatenate(kept_scores)[order]}
    return {"index": kept["index"], "divergence": kept["divergence"].astype(np.float32)}, summary


def check_data(config: FilterConfig, source: Dataset, target: Dataset) -> None:
    if source.obs_dim != target.obs_dim or source.act_dim != target.act_dim:
        raise MobodyError("LoDADA's filter needs source and target data of the same dims")
    if len(target) < config.clusters:
        raise MobodyError(
            f"LoDADA's {config.clusters} clusters need at least as many target rows, not {len(target)}"
        )


@dataclasses.dataclass(frozen=True)
class FilterArtifact:
    """LoDADA's kept source rows and their divergences on the run's datasets."""

    config: FilterConfig
    seed: int = 0
    label: str = "LoDADA filter"

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        return pair_model_path(
            "lodada-filter", CACHE_FORMAT, dataclasses.asdict(self.config), datasets, int(self.seed)
        )

    def check(self, datasets: Mapping[str, Dataset]) -> None:
        check_data(self.config, datasets["source"], datasets["target"])

    def train(self, datasets: Mapping[str, Dataset], progress: Progress | None = None):
        return make_filter(self.config, datasets["source"], datasets["target"], self.seed, progress)

    def save(self, path: Path, trained: tuple[dict, dict]) -> None:
        kept, summary = trained
        write_model(path, CACHE_FORMAT, summary, kept)

    def load(self, path: Path) -> tuple[dict, dict]:
        summary, kept = read_model(path, CACHE_FORMAT)
        return {k: np.asarray(v) for k, v in kept.items()}, summary

    def model(self, trained: tuple[dict, dict]) -> dict:
        return {k: jnp.asarray(v) for k, v in trained[0].items()}

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> dict:
        """No filter (setup keeps every row, divergence 0)."""
        return {"index": jnp.zeros(0, jnp.int32), "divergence": jnp.zeros(0, jnp.float32)}
