"""MOBODY's latent ensemble dynamics model: architecture, losses, training, inference, cache.

Typical use:

    params, info = load_or_train(Config(), source, target, seed)
    dynamics = make_dynamics(params, info)
    next_obs, reward, uncertainty = step(dynamics, obs, act, key)   # jittable
    done = termination(task)(next_obs)

See docs/dynamics.md. MOPO's Gaussian ensemble is `mobody.dynamics.gaussian` (docs/mopo.md); it
shares the holdout, bootstrap, early-stopping, snapshot and cache helpers of `training` and `cache`.
"""

from mobody.dynamics.cache import cache_key, cache_path, load, load_or_train, save
from mobody.dynamics.latent import Config, LatentModel, Params, variant_config
from mobody.dynamics.losses import Noise, batch_loss, draw_noise, loss_terms, zero_noise
from mobody.dynamics.model import (
    DEFAULT_BETA,
    Dynamics,
    StepDetails,
    make_dynamics,
    one_step_mse,
    pairwise_diff_uncertainty,
    rollout_mse,
    step,
    step_actions,
    step_details,
    termination,
)
from mobody.dynamics.training import DynamicsInfo, holdout_mse, measure_steps_per_second, train_dynamics

__all__ = [
    "DEFAULT_BETA",
    "Config",
    "Dynamics",
    "DynamicsInfo",
    "LatentModel",
    "Noise",
    "Params",
    "StepDetails",
    "batch_loss",
    "cache_key",
    "cache_path",
    "draw_noise",
    "holdout_mse",
    "load",
    "load_or_train",
    "loss_terms",
    "make_dynamics",
    "measure_steps_per_second",
    "one_step_mse",
    "pairwise_diff_uncertainty",
    "rollout_mse",
    "save",
    "step",
    "step_actions",
    "step_details",
    "termination",
    "train_dynamics",
    "variant_config",
    "zero_noise",
]
