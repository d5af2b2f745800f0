"""BOSA's conditional VAEs: the behaviour-policy CVAE, the dynamics-CVAE ensemble, their
importance-weighted log-likelihoods, and their pretraining as a cached `Artifact`.

Form of ODRL's `algo/offline_offline/bosa.py` (spec `baselines.md` §6):

- policy CVAE: encoder (s, a) -> 750 -> 750 -> (mu, log sigma) of a 2|A|-dim latent, decoder
  (s, z) -> 750 -> 750 -> tanh -> a;
- dynamics CVAE, E = 5 members: encoder (s, a, s') -> 750 -> 750 -> a 2|S|-dim latent, decoder
  (s, a, z) -> 750 -> 750 -> s';
- log sigma of the encoders clamped to [-4, 15]; a latent drawn from the prior is clipped to
  [-0.5, 0.5] (only for sampling, which BOSA never does in training);
- loss = MSE reconstruction (one z per row) + beta * KL(q(z|x) || N(0, I)), both means over rows
  and dims, beta = 0.5, Adam 1e-3 for each CVAE;
- log p(x) by the importance-weighted estimator with L samples, decoder std sqrt(beta / 4):
  log (1/L) sum_l p(x|z_l) p(z_l) / q(z_l|x), z_l ~ q(z|x).

Pretraining (the phase before any RL in ODRL) is a jitted `lax.scan` over `steps` Adam steps of
both CVAEs. The policy CVAE is fitted on the mixed batch (128 target + 128 source rows); the
dynamics CVAE on target rows only by default (the paper's p_trg = argmax of the target
likelihood) or on the mixed batch (`dynamics_data="mixed"`, ODRL's code). Rows whose next
observation is a placeholder never teach the dynamics CVAE. The trained pair is cached like a
dynamics model, keyed by its config, the datasets' checksums and the seed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import flax.linen as nn
import flax.struct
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

LOG_STD_MIN, LOG_STD_MAX = -4.0, 15.0
CACHE_FORMAT = 1
"""Part of the cache key: bump when a code change alters what pretraining produces."""
PROGRESS_EVERY = 1_000
"""Pretraining steps per compiled chunk (one progress line each)."""


@dataclasses.dataclass(frozen=True)
class CVAEConfig(Checked):
    hidden_dim: int = 750
    """Width of both hidden layers of every encoder and decoder."""
    ensemble: int = 5
    """Members of the dynamics-CVAE ensemble."""
    kl_weight: float = 0.5
    """beta: weight of the KL term, and decoder std sqrt(beta / 4) of the likelihood estimate."""
    lr: float = 1e-3
    """Adam learning rate of each CVAE."""
    steps: int = 100_000
    """Pretraining steps (ODRL's vae_iteration 1e5; its double count makes that 50k calls)."""
    source_batch: int = 128
    """Source rows per pretraining step (policy CVAE; dynamics CVAE when mixed)."""
    target_batch: int = 128
    """Target rows per pretraining step (a target-only dynamics CVAE gets source + target batch rows)."""
    dynamics_data: Literal["target", "mixed"] = "target"
    """target: the dynamics CVAE is p_trg fitted on target data (paper); mixed: ODRL's mixed batch."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.hidden_dim < 1 or self.ensemble < 1 or self.steps < 0:
            raise MobodyError("CVAE hidden_dim and ensemble must be >= 1, steps >= 0")
        if self.kl_weight <= 0 or self.lr <= 0:
            raise MobodyError("CVAE kl_weight and lr must be positive")
        if self.source_batch < 1 or self.target_batch < 1:
            raise MobodyError("CVAE batches must be at least 1 row")
        if self.dynamics_data not in ("target", "mixed"):
            raise MobodyError(f"dynamics_data must be 'target' or 'mixed', not {self.dynamics_data!r}")


# --- networks ---


class CVAE(nn.Module):
    """x | c: encoder (c, x) -> (mu, log sigma), decoder (c, z) -> x (tanh-squashed if `squash`)."""

    hidden_dim: int
    latent_dim: int
    output_dim: int
    squash: bool = False

    def setup(self):
        self.encoder = MLP((self.hidden_dim, self.hidden_dim))
        self.mean = nn.Dense(self.latent_dim)
        self.log_std = nn.Dense(self.latent_dim)
        self.decoder = MLP((self.hidden_dim, self.hidden_dim), output_dim=self.output_dim)

    def encode(self, condition: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = self.encoder(jnp.concatenate([condition, x], -1))
        return self.mean(h), jnp.clip(self.log_std(h), LOG_STD_MIN, LOG_STD_MAX)

    def decode(self, condition: jax.Array, z: jax.Array) -> jax.Array:
        out = self.decoder(jnp.concatenate([condition, z], -1))
        return jnp.tanh(out) if self.squash else out

    def __call__(self, condition: jax.Array, x: jax.Array, noise: jax.Array):
        """(reconstruction, mu, log sigma) with z = mu + sigma * noise."""
        mean, log_std = self.encode(condition, x)
        return self.decode(condition, mean + jnp.exp(log_std) * noise), mean, log_std


def policy_cvae(config: CVAEConfig, obs_dim: int, act_dim: int) -> CVAE:
    """pi_beta(a | s): latent 2|A|, tanh decoder (actions in [-1, 1])."""
    return CVAE(config.hidden_dim, 2 * act_dim, act_dim, squash=True)


def dynamics_cvae(config: CVAEConfig, obs_dim: int, act_dim: int) -> CVAE:
    """p(s' | s, a) of one member (condition: (s, a)); the ensemble stacks `config.ensemble`
    members' parameters on a leading axis and maps over it (`jax.vmap`)."""
    return CVAE(config.hidden_dim, 2 * obs_dim, obs_dim)


def _normal_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    return -0.5 * ((x - mean) * jnp.exp(-log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)


def kl_to_prior(mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Per-dim KL(N(mu, sigma^2) || N(0, 1)) = -0.5 (1 + log sigma^2 - mu^2 - sigma^2)."""
    return -0.5 * (1.0 + 2.0 * log_std - mean**2 - jnp.exp(2.0 * log_std))


def elbo_loss(module: CVAE, params, condition, x, noise, kl_weight: float) -> tuple[jax.Array, dict]:
    """mean (recon - x)^2 + beta mean KL, means over rows and dims (ODRL's vae_*_train)."""
    recon, mean, log_std = module.apply(params, condition, x, noise)
    reconstruction = jnp.mean((recon - x) ** 2)
    kl = jnp.mean(kl_to_prior(mean, log_std))
    return reconstruction + kl_weight * kl, {"reconstruction": reconstruction, "kl": kl}


def ensemble_elbo_loss(module: CVAE, params, condition, x, noise, kl_weight: float):
    """`elbo_loss` averaged over members (stacked params, noise (E, rows, latent)): ODRL's mean
    over the (E, rows, dims) reconstruction and KL tensors."""
    losses, parts = jax.vmap(lambda p, n: elbo_loss(module, p, condition, x, n, kl_weight))(params, noise)
    return losses.mean(), jax.tree.map(jnp.mean, parts)


def importance_log_likelihood(
    module: CVAE,
    params,
    condition,
    x,
    kl_weight: float,
    key: jax.Array,
    samples: int = 1,
    latent_terms: bool = True,
) -> jax.Array:
    """log p(x | c) by importance weighting with `samples` latents from q(z | c, x): (..., rows).

    w_l = log N(x; dec(c, z_l), beta / 4) + log N(z_l; 0, 1) - log q(z_l | c, x), summed over dims;
    the estimate is logsumexp_l w_l - log L. `x` is the value whose likelihood is wanted (BOSA's
    actor passes pi(s), so gradients flow through it). `latent_terms=False` is OTDF's and
    LoDADA's form: logsumexp_l log N(x; dec(c, z_l), beta / 4), without log p(z) - log q(z | c, x)
    and without - log L.
    """
    mean, log_std = module.apply(params, condition, x, method=CVAE.encode)
    noise = jax.random.normal(key, (samples, *mean.shape), mean.dtype)
    z = mean + jnp.exp(log_std) * noise
    decoded = jax.vmap(lambda zl: module.apply(params, condition, zl, method=CVAE.decode))(z)
    decoder_log_std = 0.5 * math.log(kl_weight / 4.0)
    log_px = _normal_log_prob(x, decoded, decoder_log_std).sum(-1)
    if not latent_terms:
        return jax.nn.logsumexp(log_px, axis=0)
    log_pz = _normal_log_prob(z, 0.0, 0.0).sum(-1)
    log_qz = _normal_log_prob(z, mean, log_std).sum(-1)
    return jax.nn.logsumexp(log_px + log_pz - log_qz, axis=0) - math.log(samples)


class BosaModels(flax.struct.PyTreeNode):
    """The two pretrained CVAEs BOSA reads in every update (frozen)."""

    policy: dict
    dynamics: dict
    config: CVAEConfig = flax.struct.field(pytree_node=False)
    obs_dim: int = flax.struct.field(pytree_node=False)
    act_dim: int = flax.struct.field(pytree_node=False)

    def behaviour_log_likelihood(self, observations, actions, key, samples: int = 1) -> jax.Array:
        """log pi_beta(a | s), (rows,)."""
        module = policy_cvae(self.config, self.obs_dim, self.act_dim)
        return importance_log_likelihood(
            module, self.policy, observations, actions, self.config.kl_weight, key, samples
        )

    def dynamics_log_likelihood(self, observations, actions, next_observations, key, samples: int = 1):
        """log p_trg(s' | s, a) of each member, (E, rows)."""
        module = dynamics_cvae(self.config, self.obs_dim, self.act_dim)
        condition = jnp.concatenate([observations, actions], -1)
        keys = jax.random.split(key, self.config.ensemble)
        return jax.vmap(
            lambda params, k: importance_log_likelihood(
                module, params, condition, next_observations, self.config.kl_weight, k, samples
            )
        )(self.dynamics, keys)


def init_models(config: CVAEConfig, obs_dim: int, act_dim: int, key: jax.Array) -> BosaModels:
    policy_key, dynamics_key = jax.random.split(key)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    policy = policy_cvae(config, obs_dim, act_dim).init(policy_key, obs, act, jnp.zeros((1, 2 * act_dim)))
    module = dynamics_cvae(config, obs_dim, act_dim)
    dynamics = jax.vmap(
        lambda k: module.init(k, jnp.concatenate([obs, act], -1), obs, jnp.zeros((1, 2 * obs_dim)))
    )(jax.random.split(dynamics_key, config.ensemble))
    return BosaModels(policy, dynamics, config, obs_dim, act_dim)


# --- pretraining ---


class PretrainState(flax.struct.PyTreeNode):
    models: BosaModels
    policy_opt: optax.OptState
    dynamics_opt: optax.OptState


def _device_rows(dataset: Dataset, rows: np.ndarray) -> dict[str, jax.Array]:
    return {
        "observations": jnp.asarray(dataset.observations[rows]),
        "actions": jnp.asarray(dataset.actions[rows]),
        "next_observations": jnp.asarray(dataset.next_observations[rows]),
    }


def _sample(arrays: dict, rows: int, key: jax.Array) -> dict:
    index = jax.random.randint(key, (rows,), 0, arrays["observations"].shape[0])
    return {k: v[index] for k, v in arrays.items()}


def _concat(*batches: dict) -> dict:
    return {k: jnp.concatenate([b[k] for b in batches]) for k in batches[0]}


def pretrain_step(config: CVAEConfig, data: dict, state: PretrainState, key: jax.Array):
    """One Adam step of each CVAE on freshly drawn rows: (state, metrics)."""
    models = state.models
    keys = jax.random.split(key, 6)
    policy_batch = _concat(
        _sample(data["target"], config.target_batch, keys[0]),
        _sample(data["source"], config.source_batch, keys[1]),
    )
    if config.dynamics_data == "target":
        dynamics_batch = _sample(data["target_dynamics"], config.target_batch + config.source_batch, keys[2])
    else:
        dynamics_batch = _concat(
            _sample(data["target_dynamics"], config.target_batch, keys[2]),
            _sample(data["source_dynamics"], config.source_batch, keys[3]),
        )
    obs_dim, act_dim = models.obs_dim, models.act_dim
    tx = optax.adam(config.lr)

    policy_module = policy_cvae(config, obs_dim, act_dim)
    policy_noise = jax.random.normal(keys[4], (len(policy_batch["actions"]), 2 * act_dim))
    (policy_loss, policy_parts), grads = jax.value_and_grad(
        lambda p: elbo_loss(
            policy_module,
            p,
            policy_batch["observations"],
            policy_batch["actions"],
            policy_noise,
            config.kl_weight,
        ),
        has_aux=True,
    )(models.policy)
    policy, policy_opt = adam_step(tx, grads, state.policy_opt, models.policy)

    dynamics_module = dynamics_cvae(config, obs_dim, act_dim)
    condition = jnp.concatenate([dynamics_batch["observations"], dynamics_batch["actions"]], -1)
    dynamics_noise = jax.random.normal(keys[5], (config.ensemble, len(condition), 2 * obs_dim))
    (dynamics_loss, dynamics_parts), grads = jax.value_and_grad(
        lambda p: ensemble_elbo_loss(
            dynamics_module,
            p,
            condition,
            dynamics_batch["next_observations"],
            dynamics_noise,
            config.kl_weight,
        ),
        has_aux=True,
    )(models.dynamics)
    dynamics, dynamics_opt = adam_step(tx, grads, state.dynamics_opt, models.dynamics)

    state = PretrainState(models.replace(policy=policy, dynamics=dynamics), policy_opt, dynamics_opt)
    return state, {
        "policy_loss": policy_loss,
        "policy_reconstruction": policy_parts["reconstruction"],
        "dynamics_loss": dynamics_loss,
        "dynamics_reconstruction": dynamics_parts["reconstruction"],
    }


@functools.partial(jax.jit, static_argnums=0)
def _pretrain_chunk(config: CVAEConfig, state: PretrainState, data: dict, keys: jax.Array):
    """`len(keys)` scanned pretraining steps (compiled once per config and data shapes)."""
    state, metrics = jax.lax.scan(lambda s, k: pretrain_step(config, data, s, k), state, keys)
    return state, jax.tree.map(jnp.mean, metrics)


def check_data(config: CVAEConfig, source: Dataset, target: Dataset) -> None:
    """Refuse (MobodyError) datasets the CVAEs cannot pretrain on, before anything is written."""
    if source.obs_dim != target.obs_dim or source.act_dim != target.act_dim:
        raise MobodyError(
            f"source and target dims differ: {source.obs_dim}/{source.act_dim} vs"
            f" {target.obs_dim}/{target.act_dim}"
        )
    if len(source) == 0 or len(target) == 0:
        raise MobodyError("BOSA's CVAEs need source and target rows; a dataset is empty")
    mixed = config.dynamics_data == "mixed"
    if np.all(target.next_observation_missing) or (mixed and np.all(source.next_observation_missing)):
        raise MobodyError("no rows with a real next observation to fit BOSA's dynamics CVAE on")


def pretrain_data(config: CVAEConfig, source: Dataset, target: Dataset) -> dict:
    """Device arrays the pretraining samples from (dynamics rows: real next observations only)."""
    check_data(config, source, target)
    target_usable = np.flatnonzero(~target.next_observation_missing)
    source_usable = np.flatnonzero(~source.next_observation_missing)
    data = {
        "source": _device_rows(source, np.arange(len(source))),
        "target": _device_rows(target, np.arange(len(target))),
        "target_dynamics": _device_rows(target, target_usable),
    }
    if config.dynamics_data == "mixed":
        data["source_dynamics"] = _device_rows(source, source_usable)
    return data


def pretrain(
    config: CVAEConfig, source: Dataset, target: Dataset, seed: int, progress: Progress | None = None
) -> tuple[BosaModels, dict]:
    """Both CVAEs after `config.steps` pretraining steps, and a summary of the last chunk's losses."""
    data = pretrain_data(config, source, target)
    init_key, train_key = jax.random.split(jax.random.PRNGKey(seed))
    models = init_models(config, target.obs_dim, target.act_dim, init_key)
    tx = optax.adam(config.lr)
    state = PretrainState(models, tx.init(models.policy), tx.init(models.dynamics))

    done, summary = 0, {}
    start = time.perf_counter()
    while done < config.steps:
        length = min(PROGRESS_EVERY, config.steps - done)
        keys = jax.random.split(jax.random.fold_in(train_key, done), length)
        state, metrics = _pretrain_chunk(config, state, data, keys)
        done += length
        summary = {k: float(v) for k, v in metrics.items()}
        if not all(np.isfinite(list(summary.values()))):
            raise MobodyError(f"BOSA CVAE pretraining diverged by step {done}: {summary}")
        if progress is not None:
            elapsed = time.perf_counter() - start
            progress(
                {
                    "phase": "pretrain",
                    "epoch": math.ceil(done / PROGRESS_EVERY),
                    "grad_steps": done,
                    "steps_per_second": done / max(elapsed, 1e-9),
                    "summary": ", ".join(f"{k} {v:.4g}" for k, v in summary.items()),
                }
            )
    return state.models, {"steps": done, **summary}


@dataclasses.dataclass(frozen=True)
class CVAEArtifact:
    """BOSA's pretrained CVAE pair on the run's `source` and `target` datasets."""

    config: CVAEConfig
    seed: int = 0
    label: str = "BOSA CVAEs"

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        config = dataclasses.asdict(self.config)
        return pair_model_path("bosa-cvae", CACHE_FORMAT, config, datasets, int(self.seed))

    def check(self, datasets: Mapping[str, Dataset]) -> None:
        check_data(self.config, datasets["source"], datasets["target"])

    def train(self, datasets: Mapping[str, Dataset], progress: Progress | None = None):
        return pretrain(self.config, datasets["source"], datasets["target"], self.seed, progress)

    def save(self, path: Path, trained: tuple[BosaModels, dict]) -> None:
        models, summary = trained
        info = {"summary": summary, "obs_dim": models.obs_dim, "act_dim": models.act_dim}
        write_model(path, CACHE_FORMAT, info, {"policy": models.policy, "dynamics": models.dynamics})

    def load(self, path: Path) -> tuple[BosaModels, dict]:
        info, arrays = read_model(path, CACHE_FORMAT)
        models = BosaModels(
            arrays["policy"], arrays["dynamics"], self.config, int(info["obs_dim"]), int(info["act_dim"])
        )
        return models, info["summary"]

    def model(self, trained: tuple[BosaModels, dict]) -> BosaModels:
        return trained[0]

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> BosaModels:
        return init_models(self.config, obs_dim, act_dim, key)
