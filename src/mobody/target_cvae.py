"""The target-behaviour CVAE of OTDF and LoDADA (spec `newer-methods.md` §2.5, §3.2): BOSA's policy
CVAE (`mobody.cvae`: encoder (s, a) -> 750 -> 750 -> a 2|A|-dim latent, tanh decoder (s, z) ->
750 -> 750 -> a), fitted on target (s, a) only, 10,000 Adam steps of 128 rows, lr 1e-3, loss
MSE + 0.5 KL (`cvae.elbo_loss`); frozen afterwards. A cached `Artifact` per config, data and seed.

Their actors add -lambda mean log p_hat(pi(s) | s) with S = 10 latents (`log_likelihood`): the
references' estimate omits log p(z) - log q(z | s, a) and - log S (`latent_terms=False`); the
default here is the importance-weighted estimate BOSA uses (`cvae.importance_log_likelihood`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody.artifacts import Progress, train_in_chunks
from mobody.checks import Checked
from mobody.cvae import elbo_loss, importance_log_likelihood, policy_cvae
from mobody.data.dataset import Dataset
from mobody.errors import MobodyError
from mobody.model_files import pair_model_path, read_model, write_model
from mobody.nets import adam_step

CACHE_FORMAT = 1
"""Part of the cache key: bump when a code change alters what pretraining produces."""


@dataclasses.dataclass(frozen=True)
class TargetCVAEConfig(Checked):
    hidden_dim: int = 750
    """Width of both hidden layers of the encoder and the decoder."""
    kl_weight: float = 0.5
    """beta: weight of the KL term, and decoder std sqrt(beta / 4) of the likelihood estimate."""
    lr: float = 1e-3
    """Adam learning rate."""
    pretrain_steps: int = 10_000
    """Pretraining steps on target rows."""
    batch: int = 128
    """Target rows per pretraining step."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kl_weight <= 0:
            raise MobodyError("the CVAE's kl_weight must be positive")


class TargetCVAE(flax.struct.PyTreeNode):
    """The frozen CVAE pi_target(a | s)."""

    params: dict
    config: TargetCVAEConfig = flax.struct.field(pytree_node=False)
    obs_dim: int = flax.struct.field(pytree_node=False)
    act_dim: int = flax.struct.field(pytree_node=False)

    def log_likelihood(self, observations, actions, key, samples: int, latent_terms: bool = True):
        """log p_hat(a | s), (rows,); gradients flow through `actions`."""
        module = policy_cvae(self.config, self.obs_dim, self.act_dim)
        return importance_log_likelihood(
            module, self.params, observations, actions, self.config.kl_weight, key, samples, latent_terms
        )


def init_cvae(config: TargetCVAEConfig, obs_dim: int, act_dim: int, key: jax.Array) -> TargetCVAE:
    module = policy_cvae(config, obs_dim, act_dim)
    params = module.init(key, jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)), jnp.zeros((1, 2 * act_dim)))
    return TargetCVAE(params, config, obs_dim, act_dim)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _pretrain_chunk(config: TargetCVAEConfig, obs_dim: int, act_dim: int, data: dict, state, keys):
    module, tx = policy_cvae(config, obs_dim, act_dim), optax.adam(config.lr)

    def body(state, key):
        params, opt = state
        row_key, noise_key = jax.random.split(key)
        rows = jax.random.randint(row_key, (config.batch,), 0, data["actions"].shape[0])
        noise = jax.random.normal(noise_key, (config.batch, 2 * act_dim))
        (loss, parts), grads = jax.value_and_grad(
            lambda p: elbo_loss(
                module, p, data["observations"][rows], data["actions"][rows], noise, config.kl_weight
            ),
            has_aux=True,
        )(params)
        params, opt = adam_step(tx, grads, opt, params)
        return (params, opt), {"cvae_loss": loss, **parts}

    state, metrics = jax.lax.scan(body, state, keys)
    return state, jax.tree.map(jnp.mean, metrics)


def pretrain(
    config: TargetCVAEConfig, target: Dataset, seed: int, progress: Progress | None = None
) -> tuple[TargetCVAE, dict]:
    """The CVAE after `config.pretrain_steps` steps on the target rows, and the last chunk's losses."""
    if len(target) == 0:
        raise MobodyError("the target-behaviour CVAE needs target rows; the target dataset is empty")
    data = {"observations": jnp.asarray(target.observations), "actions": jnp.asarray(target.actions)}
    init_key, train_key = jax.random.split(jax.random.PRNGKey(seed))
    cvae = init_cvae(config, target.obs_dim, target.act_dim, init_key)
    state = (cvae.params, optax.adam(config.lr).init(cvae.params))
    (params, _), summary = train_in_chunks(
        lambda state, keys: _pretrain_chunk(config, target.obs_dim, target.act_dim, data, state, keys),
        state, config.pretrain_steps, train_key, "target CVAE", progress,
    )  # fmt: skip
    return cvae.replace(params=params), summary


@dataclasses.dataclass(frozen=True)
class TargetCVAEArtifact:
    """The target-behaviour CVAE on the run's `target` dataset (the key hashes both datasets)."""

    config: TargetCVAEConfig
    seed: int = 0
    label: str = "target CVAE"

    def cache_path(self, datasets: Mapping[str, Dataset]) -> Path:
        return pair_model_path(
            "target-cvae", CACHE_FORMAT, dataclasses.asdict(self.config), datasets, int(self.seed)
        )

    def train(self, datasets: Mapping[str, Dataset], progress: Progress | None = None):
        return pretrain(self.config, datasets["target"], self.seed, progress)

    def save(self, path: Path, trained: tuple[TargetCVAE, dict]) -> None:
        cvae, summary = trained
        info = {"summary": summary, "obs_dim": cvae.obs_dim, "act_dim": cvae.act_dim}
        write_model(path, CACHE_FORMAT, info, {"params": cvae.params})

    def load(self, path: Path) -> tuple[TargetCVAE, dict]:
        info, arrays = read_model(path, CACHE_FORMAT)
        return TargetCVAE(arrays["params"], self.config, int(info["obs_dim"]), int(info["act_dim"])), info[
            "summary"
        ]

    def model(self, trained: tuple[TargetCVAE, dict]) -> TargetCVAE:
        return trained[0]

    def untrained(self, obs_dim: int, act_dim: int, key: jax.Array) -> TargetCVAE:
        return init_cvae(self.config, obs_dim, act_dim, key)
