"""Score a latent model that is still training: the best snapshots in its `.partial` checkpoint
(read only; the training goes on), along the same new target rows of the data's behaviour policy
as `mobody dynamics eval MODEL --behaviour-transitions N` scores finished models (same --seed:
same rows, the checksum printed), so a MOBODY model in training compares with a finished MOPO one.

    MOBODY_DATA=STORE python scripts/latent_partial_eval.py STORE/dynamics/KEY.msgpack.partial \
        --task hopper-friction-0.1 --data medium-s0-9668c302 [--transitions 5000] [--seed 0]

The checkpoint does not hold the model's config: the default architecture is assumed (MOBODY's
and its `encoder_2025` variant's), and a checkpoint of another is refused. The elites are the
members with the lowest best holdout MSE so far, as training ends.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mobody.data.pairs import training_pair
from mobody.data.policy_files import collecting_policy
from mobody.dynamics import latent, scoring
from mobody.errors import MobodyError
from mobody.model_files import Checkpoint
from mobody.train import PRESETS


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("partial", type=Path)
    parser.add_argument("--task", required=True)
    parser.add_argument("--data", default=None)
    parser.add_argument("--transitions", type=int, default=5000)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        saved = Checkpoint(args.partial).read() if args.partial.is_file() else None
        if saved is None:
            raise MobodyError(f"{args.partial}: not a training checkpoint")
        record, raw = saved
        datasets = training_pair(args.task, PRESETS["default"].data, name=args.data)
        target = datasets["target"]
        config = latent.Config()
        model = latent.LatentModel(config, target.obs_dim, target.act_dim)
        template = model.init(jax.random.PRNGKey(0))
        shapes = jax.tree.map(np.shape, template)
        if "best" not in raw or jax.tree.map(np.shape, raw["best"]) != shapes:
            raise MobodyError(
                f"{args.partial}: not a default-architecture latent model of {args.task}'s robot"
            )
        best = np.asarray(record["stopping"]["best"], dtype=np.float64)
        elites = np.argsort(best)[: config.num_elites]
        params = jax.tree.map(jnp.asarray, raw["best"])
        dynamics = latent.LatentDynamics(params=params, elites=jnp.asarray(elites, jnp.int32), model=model)
        result = {
            "checkpoint": str(args.partial),
            "phase": record.get("phase"),
            "epochs": len(record.get("val_history", [])),
            "elites_best_holdout_mse": float(best[elites].mean()),
        }
        seed = scoring.BEHAVIOUR_SEED_OFFSET + args.seed
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), 3)
        for mode in scoring.MODES:
            policy, _ = collecting_policy(target, seed)  # a fresh policy: the same noise, the same rows
            along = scoring.policy_mse(
                dynamics, args.task, policy, args.transitions, args.horizon, key, seed, mode
            )
            result[mode] = {
                k: along[k] for k in ("transitions", "transitions_checksum", "one_step", "rollout")
            }
    except MobodyError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
