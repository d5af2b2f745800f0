"""MOBODY's latent ensemble dynamics model: architecture, losses, training, inference, cache.

Typical use:

    params, info = load_or_train(Config(), source, target, seed)    # or LatentArtifact(config, seed)
    dynamics = make_dynamics(params, info)
    next_obs, reward, uncertainty = step(dynamics, obs, act, key, penalty=5.0)   # jittable
    done = termination(task)(next_obs)                               # mobody.dynamics.termination

Modules: `config` (Config, variant_config, LatentInfo), `model` (LatentModel), `losses`,
`training` (train_latent), `inference` (LatentDynamics, step, MSEs), `cache` (keys, files),
`artifact` (LatentArtifact, load_or_train). See docs/dynamics.md.
"""

from mobody.dynamics.latent.artifact import LatentArtifact, load_or_train
from mobody.dynamics.latent.cache import (
    CACHE_FORMAT,
    OPTIONAL_FIELDS,
    cache_key,
    cache_path,
    key_config,
    load,
    save,
)
from mobody.dynamics.latent.config import DOMAINS, TRAIN_DOMAINS, VARIANTS, Config, LatentInfo, variant_config
from mobody.dynamics.latent.inference import (
    LatentDynamics,
    StepDetails,
    make_dynamics,
    pairwise_diff_uncertainty,
    policy_value,
    predict,
    step,
    step_actions,
    step_details,
)
from mobody.dynamics.latent.losses import Noise, batch_loss, draw_noise, loss_terms, zero_noise
from mobody.dynamics.latent.model import LatentModel, Params
from mobody.dynamics.latent.training import holdout_mse, measure_steps_per_second, train_latent

__all__ = [
    "CACHE_FORMAT",
    "DOMAINS",
    "OPTIONAL_FIELDS",
    "TRAIN_DOMAINS",
    "Config",
    "LatentArtifact",
    "LatentDynamics",
    "LatentInfo",
    "LatentModel",
    "Noise",
    "Params",
    "StepDetails",
    "batch_loss",
    "cache_key",
    "cache_path",
    "draw_noise",
    "holdout_mse",
    "key_config",
    "load",
    "load_or_train",
    "loss_terms",
    "make_dynamics",
    "measure_steps_per_second",
    "pairwise_diff_uncertainty",
    "policy_value",
    "predict",
    "save",
    "step",
    "step_actions",
    "step_details",
    "train_latent",
    "VARIANTS",
    "variant_config",
    "zero_noise",
]
