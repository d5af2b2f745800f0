"""`mobody dynamics`: MOBODY's dynamics model on its own (train, evaluate)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
import tyro

from mobody.checks import check_seed
from mobody.cli.common import console, err_console, subcommand
from mobody.dynamics.latent import VARIANTS
from mobody.errors import MobodyError


def _dynamics_datasets(task: str, preset: str, data: str | None):
    """The pair a `mobody train --preset PRESET [--data DATA]` run of `task` trains on."""
    from mobody.data.pairs import training_pair
    from mobody.train import PRESETS

    return training_pair(task, PRESETS[preset].data, name=data)


def _dynamics_config(variant: str, preset: str):
    from mobody.algos import mobody as mobody_algo
    from mobody.dynamics import latent

    base = mobody_algo.smoke(mobody_algo.Config()).dynamics if preset == "smoke" else latent.Config()
    try:
        return latent.variant_config(variant, base)
    except ValueError as error:
        raise MobodyError(str(error)) from None


@dataclasses.dataclass(frozen=True)
class DynamicsTrain:
    """Train (or load from the cache) MOBODY's latent dynamics ensemble for a task."""

    task: str
    """Task whose source and target datasets train the model."""
    variant: Literal[VARIANTS] = "mobody"
    """mobody, no_cycle (A3), target_only (A1), combined or pretrain_finetune (Table 3)."""
    seed: int = 0
    """Seed of training (part of the cache key; not of the data, as for `mobody train`)."""
    preset: Literal["default", "smoke"] = "default"
    """default: the authors' model and data; smoke: a tiny model on tiny data (tests)."""
    data: str | None = None
    """Dataset pair in the store (default: imported if present, else the preset's of data seed 0)."""
    retrain: bool = False
    """Train even if the model is cached."""
    max_epochs: int | None = None
    """Cap on epochs per training phase (default: early stopping only, as the authors). Part of
    the cache key: pass the same value as `--mobody.dynamics.max-epochs` to reuse the model."""
    max_source_rows: int | None = None
    """Train on a random subset of this many source rows (default: all, as the authors): a CPU
    budget that still reaches early stopping. Part of the cache key, like `--max-epochs`
    (`--mobody.dynamics.max-source-rows`)."""

    def run(self) -> int:
        from mobody.artifacts import obtain
        from mobody.dynamics import latent
        from mobody.progress import epoch_lines

        check_seed(self.seed)
        if self.max_epochs is not None and self.max_epochs < 1:
            raise MobodyError("--max-epochs must be at least 1")
        if self.max_source_rows is not None and self.max_source_rows < 1:
            raise MobodyError("--max-source-rows must be at least 1")
        datasets = _dynamics_datasets(self.task, self.preset, self.data)
        config = dataclasses.replace(
            _dynamics_config(self.variant, self.preset),
            max_epochs=self.max_epochs,
            max_source_rows=self.max_source_rows,
        )
        artifact = latent.LatentArtifact(config, self.seed, label=f"{self.variant} dynamics")
        # the key hashes both datasets (1M source rows): computed once, for the message and the cache
        path = artifact.cache_path(datasets)
        cached = path.exists() and not self.retrain
        progress = epoch_lines(err_console, artifact.label)
        _, info = obtain(artifact, datasets, progress, self.retrain, path)
        console.print(
            f"{'loaded' if cached else 'trained'} {self.variant} dynamics for {self.task}: {path}\n"
            f"  {info.epochs} epochs ({info.stop_reason}), {info.grad_steps} ensemble steps"
            f" in {info.train_seconds:.0f} s ({info.steps_per_second:.1f} steps/s)\n"
            f"  elites {list(info.elites)}; best target-holdout MSE"
            f" {' '.join(f'{m:.4g}' for m in info.best_holdout_mse)}",
            highlight=False,
            soft_wrap=True,
        )
        return 0


@dataclasses.dataclass(frozen=True)
class DynamicsEval:
    """One-step MSE on the held-out target rows and open-loop rollout MSE along target episodes."""

    model: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="MODEL_OR_RUN")]
    """A cached model file (`mobody dynamics train` prints it) or a MOBODY run directory."""
    task: str | None = None
    """Task of the model (read from the run directory when given one)."""
    horizon: int = 5
    """Rollout length for the rollout MSE."""
    preset: Literal["default", "smoke"] = "default"
    """Which datasets the model was trained on (default or smoke)."""
    data: str | None = None
    """Dataset pair in the store."""
    seed: int = 0
    """Seed of the model's sampling noise."""
    policy_transitions: int = 0
    """With a MOBODY run directory: also collect this many target-domain transitions with the
    run's final policy and report the model's MSE along them (the paper's Table 3 measure)."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:

        import jax

        from mobody.dynamics import latent

        path = Path(self.model)
        task, datasets = self.task, None
        check_seed(self.seed)
        if self.horizon < 1:
            raise MobodyError("--horizon must be at least 1")
        if self.policy_transitions < 0:
            raise MobodyError("--policy-transitions must not be negative")
        if self.policy_transitions and not path.is_dir():
            raise MobodyError("--policy-transitions needs a MOBODY run directory (its policy collects them)")
        if path.is_dir():
            from mobody.algos import mobody as mobody_algo
            from mobody.train import TrainConfig, from_dict, read_run_config, run_datasets

            saved = read_run_config(self.model)
            if saved["algo"] != "mobody":
                raise MobodyError(f"{self.model}: a {saved['algo']} run has no dynamics model")
            task = saved["task"]
            config = from_dict(mobody_algo.Config, saved["algo_config"])
            # the rows the run trained on (and its model with them): `--target-rows` cuts the target
            train = from_dict(TrainConfig, saved["train"])
            datasets = run_datasets(_dynamics_datasets(task, self.preset, self.data), train)
            path = latent.LatentArtifact(
                mobody_algo.dynamics_config(config), config.dynamics_seed
            ).cache_path(datasets)
        if task is None:
            raise MobodyError("--task is required with a model file")
        if not path.exists():
            raise MobodyError(f"{path}: no such dynamics model (train it with `mobody dynamics train`)")
        if self.horizon < 1:
            raise MobodyError("--horizon must be at least 1")
        try:
            params, info = latent.load(path)
        except Exception as error:
            raise MobodyError(f"{path}: not a dynamics model ({error})") from None
        from mobody import envs

        robot = envs.get_task(task).robot_spec
        if (info.obs_dim, info.act_dim) != (robot.obs_dim, robot.act_dim):
            raise MobodyError(
                f"{path} models a robot with obs {info.obs_dim} and act {info.act_dim};"
                f" {task}'s robot has obs {robot.obs_dim} and act {robot.act_dim}: not its model"
            )  # checked before any data is built for the task
        if datasets is None:
            datasets = _dynamics_datasets(task, self.preset, self.data)
        target = info.trained_target(datasets["target"])  # a --target-rows model: its rows only
        if target is None:
            raise MobodyError(f"{path} was trained on other target data than {task}'s {self.preset} data")
        dynamics = latent.make_dynamics(params, info)
        key = jax.random.PRNGKey(self.seed)
        holdout = target.select(np.asarray(info.target_holdout, dtype=np.int64))
        result = {
            "model": str(path),
            "task": task,
            "one_step_mse_holdout": latent.one_step_mse(dynamics, holdout, key),
            "rollout_horizon": self.horizon,
        }
        rollout = latent.rollout_mse(dynamics, target, self.horizon, jax.random.fold_in(key, 1))
        result["rollout_mse"] = float(rollout["mse"])
        result["rollout_starts"] = int(rollout["num_starts"])
        if self.policy_transitions:
            along = self._along_policy(datasets, dynamics, jax.random.fold_in(key, 2))
            result["policy_transitions"] = along["transitions"]
            result["policy_one_step_mse"] = along["one_step"]
            result["policy_rollout_mse"] = along["rollout"]
            result["policy_rollout_starts"] = along["rollout_starts"]
        if self.json:
            print(json.dumps(result))
            return 0
        console.print(
            f"{task}: one-step MSE on {len(holdout)} held-out target rows"
            f" {result['one_step_mse_holdout']:.4g};"
            f" {self.horizon}-step rollout MSE along target episodes {result['rollout_mse']:.4g}"
            f" ({result['rollout_starts']} starts)",
            highlight=False,
        )
        if self.policy_transitions:
            console.print(
                f"along {result['policy_transitions']} target transitions of the run's policy: one-step MSE"
                f" {result['policy_one_step_mse']:.4g}; {self.horizon}-step rollout MSE"
                f" {result['policy_rollout_mse']:.4g} ({result['policy_rollout_starts']} starts)",
                highlight=False,
            )
        return 0

    def _along_policy(self, datasets, dynamics, key) -> dict:
        """The model's MSE along target-domain transitions of the run's final policy
        (deterministic actions)."""
        import jax
        import jax.numpy as jnp

        from mobody.dynamics import latent
        from mobody.train import Run

        run = Run.resume(Path(self.model), datasets)
        state, _ = run.trained_state()
        act = jax.jit(lambda obs: run.algo.act(run.config, run.spec, state, obs))
        policy = lambda obs: np.asarray(act(jnp.asarray(obs, jnp.float32)))  # noqa: E731
        return latent.policy_mse(
            dynamics, run.task, policy, self.policy_transitions, self.horizon, key, seed=self.seed + 7
        )


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """MOBODY's dynamics model on its own: train, evaluate."""

    command: Union[subcommand(DynamicsTrain, "train"), subcommand(DynamicsEval, "eval")]

    def run(self) -> int:
        return self.command.run()
