"""MOPO's Gaussian ensemble dynamics model (spec `baselines.md` §4), following OfflineRL-Kit.

Per member k of E (default 7): a Swish MLP on the standardised input [s, a] (3 x 256 in the MOBODY
paper's MOPO; OfflineRL-Kit's default is 4 x 200) whose output is the mean and the log-variance of
a diagonal Gaussian over [s' - s, r]. The log-variance is soft-clamped between learnable bounds
shared by the members (max init 0.5, min init -10):

    logvar = max_lv - softplus(max_lv - raw);   logvar = min_lv + softplus(logvar - min_lv).

Training (`train_gaussian`), on the rows of D_src and D_trg that have a next observation, pooled:

1. a holdout of min(20% N, 1000) pooled rows; the input standardiser (mean, std with std < 1e-12
   set to 1) is fitted on the training rows; targets are not normalised;
2. each member draws one bootstrap of the training rows; every epoch reshuffles each member's
   rows and makes one pass of batches of 256, each an Adam step (lr 1e-3) on

       sum_k [ mean((mu_k - y)^2 exp(-logvar_k)) + mean(logvar_k) ]
       + sum_l w_l * 0.5 * ||W_l||^2 + 0.01 * (sum max_lv - sum min_lv),

   the decay over every member's kernel of layer l (biases and bounds are not decayed);
3. after each epoch, each member's holdout MSE of the mean over all output dims; a member that
   improves by more than 1% of its best gets a snapshot; stop after 5 epochs with no
   improvement (or at `max_epochs`); the snapshots are restored (the shared log-variance bounds
   keep their last values, as OfflineRL-Kit) and the 5 best members are the elites.

A model step (`step`) samples one random elite's Gaussian per row; the penalty is MOPO's
"aleatoric" u = max over *all* members of ||sigma_k||_2 (sigma over every output, reward included),
and the returned reward is r - penalty * u.

Deliberate deviations from OfflineRL-Kit (also in docs/fidelity.md): the short last batch of a
pass is padded and masked (same means as a smaller batch); only the chosen elite's noise is drawn
(OfflineRL-Kit samples every member and keeps one: the same distribution); holdout, bootstrap
and shuffles come from generators seeded by `seed`, and each epoch shuffles before its pass
(OfflineRL-Kit's first epoch uses the unshuffled bootstrap, also uniform); `max_epochs` may cap
training for affordable runs (None, the default, is early stopping only).

Modules: `config` (Config, GaussianInfo), `model` (GaussianModel, standardiser), `losses`,
`training` (train_gaussian), `inference` (GaussianDynamics, step), `cache` (keys, files),
`artifact` (GaussianArtifact, load_or_train). See docs/mopo.md.
"""

from mobody.dynamics.gaussian.artifact import GaussianArtifact, load_or_train
from mobody.dynamics.gaussian.cache import CACHE_FORMAT, cache_key, cache_path, load, save
from mobody.dynamics.gaussian.config import Config, GaussianInfo, smoke_config
from mobody.dynamics.gaussian.inference import (
    GaussianDynamics,
    StepDetails,
    aleatoric_uncertainty,
    make_dynamics,
    step,
    step_details,
    untrained_dynamics,
)
from mobody.dynamics.gaussian.losses import batch_loss, gaussian_nll, logvar_bound_loss, weight_decay
from mobody.dynamics.gaussian.model import GaussianModel, Params, Scaler, fit_scaler, soft_clamp, standardise
from mobody.dynamics.gaussian.training import (
    holdout_mse,
    init_optimiser,
    measure_steps_per_second,
    pooled_arrays,
    train_epoch,
    train_gaussian,
)

__all__ = [
    "smoke_config",
    "CACHE_FORMAT",
    "Config",
    "GaussianArtifact",
    "GaussianDynamics",
    "GaussianInfo",
    "GaussianModel",
    "Params",
    "Scaler",
    "StepDetails",
    "aleatoric_uncertainty",
    "batch_loss",
    "cache_key",
    "cache_path",
    "fit_scaler",
    "gaussian_nll",
    "holdout_mse",
    "init_optimiser",
    "load",
    "load_or_train",
    "logvar_bound_loss",
    "make_dynamics",
    "measure_steps_per_second",
    "pooled_arrays",
    "save",
    "soft_clamp",
    "standardise",
    "step",
    "step_details",
    "train_epoch",
    "train_gaussian",
    "untrained_dynamics",
    "weight_decay",
]
