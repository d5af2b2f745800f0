"""Learned dynamics models for model-based rollouts: MOBODY's latent ensemble and MOPO's Gaussian one.

Layout:

- `latent/`: MOBODY's latent ensemble (config, model, losses, training, inference, cache,
  artifact); docs/dynamics.md.
- `gaussian/`: MOPO's Gaussian ensemble, in the same modules; docs/mopo.md.
- shared by both: `ensemble` (per-member Swish MLPs, their initialisation, member means),
  `fitting` (holdout split, bootstraps, batches, snapshots, early stopping, step clock),
  `termination` (the env rule with the divergence guard, for rollouts of either model). The
  model files (content keys, `data_dir()/dynamics/`) are `mobody.model_files`, a layer below.

Each wing's `LatentArtifact` / `GaussianArtifact` is a `mobody.artifacts.Artifact`: trained once
per config, data and seed, and cached (`mobody.artifacts.obtain`). Typical use:

    from mobody.dynamics import latent, termination
    params, info = latent.load_or_train(latent.Config(), source, target, seed)
    dynamics = latent.make_dynamics(params, info)
    next_obs, reward, uncertainty = latent.step(dynamics, obs, act, key, penalty=5.0)   # jittable
    done = termination(task)(next_obs)
"""

from mobody.dynamics import gaussian, latent
from mobody.dynamics.termination import termination

__all__ = ["gaussian", "latent", "termination"]
