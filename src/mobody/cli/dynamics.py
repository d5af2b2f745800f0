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
    """A dynamics model's next-state MSE on target data: MOBODY's latent model or MOPO's Gaussian one."""

    model: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="MODEL_OR_RUN")]
    """A cached model file (`mobody dynamics train` prints it; a run's result.json names its
    models), or the directory of a run that trained one (MOBODY, MOPO)."""
    task: str | None = None
    """Task of the model (read from the run directory when given one)."""
    horizon: int = 5
    """Rollout length for the rollout MSE."""
    preset: Literal["default", "smoke"] = "default"
    """Which datasets the model was trained on (default or smoke)."""
    data: str | None = None
    """Dataset pair in the store."""
    seed: int = 0
    """Seed of the model's sampling noise (and of the new episodes below)."""
    policy_transitions: int = 0
    """With a run directory: also collect this many target-domain transitions with the run's final
    policy and report the model's MSE along them (the paper's Table 3 measure)."""
    behaviour_transitions: int = 0
    """Also collect this many new target-domain transitions with the policy that collected the
    target data (no model trained on them) and report the model's MSE along them: at one --seed
    every model of a task is scored on the same rows (their checksum is printed), so MOBODY's and
    MOPO's models compare."""
    mode: Literal["sample", "elite_mean"] = "sample"
    """What is scored: sample, the next state the model's rollouts use (a noisy elite sample);
    elite_mean, the mean of its elites' predictions."""
    breakdown: bool = False
    """With --behaviour-transitions N: also say where the model's one-step error comes from, on
    those N new target rows and on N new source-domain rows of the policy that collected the
    source data (elites' means): beside predicting no change, the worst state dims, and for a
    latent model its source action encoder and its latent's reconstruction of s' (how much the
    latent loses of a state)."""
    json: bool = False
    """Print one JSON line."""

    def run(self) -> int:
        import jax

        from mobody.dynamics import scoring

        check_seed(self.seed)
        if self.horizon < 1:
            raise MobodyError("--horizon must be at least 1")
        if self.policy_transitions < 0 or self.behaviour_transitions < 0:
            raise MobodyError("--policy-transitions and --behaviour-transitions must not be negative")
        if self.policy_transitions and not Path(self.model).is_dir():
            raise MobodyError("--policy-transitions needs a run directory (its policy collects them)")
        if self.breakdown and not self.behaviour_transitions:
            raise MobodyError("--breakdown needs --behaviour-transitions N (the new rows it is measured on)")
        path, task, datasets = self._model_file()
        kind, dynamics, info = scoring.load_model(path)
        from mobody import envs

        robot = envs.get_task(task).robot_spec
        if (info.obs_dim, info.act_dim) != (robot.obs_dim, robot.act_dim):
            raise MobodyError(
                f"{path} models a robot with obs {info.obs_dim} and act {info.act_dim};"
                f" {task}'s robot has obs {robot.obs_dim} and act {robot.act_dim}: not its model"
            )  # checked before any data is built for the task
        if datasets is None:
            datasets = _dynamics_datasets(task, self.preset, self.data)
        target, holdout = _target_holdout(kind, info, path, datasets, task, self.preset)
        behaviour = source_behaviour = None
        if self.behaviour_transitions:  # found (or refused) before any scoring
            from mobody.data.policy_files import collecting_policy

            behaviour = collecting_policy(datasets["target"], scoring.BEHAVIOUR_SEED_OFFSET + self.seed)
            if self.breakdown:
                if datasets.get("source") is None:
                    raise MobodyError("--breakdown needs the source data (its behaviour policy's new rows)")
                source_behaviour = collecting_policy(
                    datasets["source"], scoring.BEHAVIOUR_SEED_OFFSET + self.seed
                )
        key = jax.random.PRNGKey(self.seed)
        # a Gaussian model's holdout is pooled with the source: it may hold few target rows, or none
        held = None if holdout is None else scoring.one_step_mse(dynamics, holdout, key, self.mode)
        result = {
            "model": str(path),
            "kind": kind,
            "task": task,
            "holdout_rows": 0 if holdout is None else len(holdout),
            "mode": self.mode,
            "one_step_mse_holdout": held,
            "rollout_horizon": self.horizon,
        }
        rollout = scoring.rollout_mse(dynamics, target, self.horizon, jax.random.fold_in(key, 1), self.mode)
        result["rollout_mse"] = float(rollout["mse"])
        result["rollout_starts"] = int(rollout["num_starts"])
        one_step = "no held-out target rows" if held is None else (
            f"one-step MSE on {result['holdout_rows']} held-out target rows {held:.4g}")  # fmt: skip
        lines = [
            f"{task} ({kind} model, {self.mode}): {one_step}; {self.horizon}-step rollout MSE along"
            f" target episodes {result['rollout_mse']:.4g} ({result['rollout_starts']} starts)"
        ]
        if self.policy_transitions:
            rows = scoring.new_transitions(
                task, self._run_policy(datasets), self.policy_transitions, self.seed + 7
            )
            along = self._along(dynamics, rows, jax.random.fold_in(key, 2))
            result |= {f"policy_{k}": v for k, v in along.items()}
            lines.append(self._line("the run's policy", along))
        table = None
        if behaviour is not None:
            (policy, policy_file), seed = behaviour, scoring.BEHAVIOUR_SEED_OFFSET + self.seed
            rows = scoring.new_transitions(task, policy, self.behaviour_transitions, seed)
            along = self._along(dynamics, rows, jax.random.fold_in(key, 3))
            result |= {f"behaviour_{k}": v for k, v in along.items()} | {"behaviour_policy": policy_file.name}
            lines.append(self._line(f"the target data's behaviour policy ({policy_file.name})", along))
            if source_behaviour is not None:
                source_policy, source_file = source_behaviour
                source_rows = scoring.new_transitions(
                    task, source_policy, self.behaviour_transitions, seed, "source"
                )
                parts = {
                    "target": scoring.error_parts(dynamics, rows),
                    "source": scoring.error_parts(dynamics, source_rows),
                }
                parts["target"]["policy"], parts["source"]["policy"] = policy_file.name, source_file.name
                result["breakdown"] = parts
                table = _breakdown_table(parts)
        if self.json:
            print(json.dumps(result))
            return 0
        for line in lines:
            console.print(line, highlight=False, soft_wrap=True)
        if table is not None:
            console.print(table)
        return 0

    def _model_file(self):
        """(model file, task, the run's datasets or None) for the positional argument."""
        path, task = Path(self.model), self.task
        if not path.is_dir():
            if task is None:
                raise MobodyError("--task is required with a model file")
            if not path.exists():
                raise MobodyError(f"{path}: no such dynamics model (train it with `mobody dynamics train`)")
            return path, task, None
        from mobody.algos.registry import ALGORITHMS
        from mobody.dynamics import gaussian, latent
        from mobody.train import read_run_config, saved_run

        task = read_run_config(self.model)["task"]
        # the rows the run trained on (and its model with them: `--target-rows` cuts the target),
        # checked against the run's checksums
        saved, config, _, datasets = saved_run(path, _dynamics_datasets(task, self.preset, self.data))
        found = list(ALGORITHMS[saved["algo"]].artifacts(config).values())
        found = [a for a in found if isinstance(a, latent.LatentArtifact | gaussian.GaussianArtifact)]
        if not found:
            raise MobodyError(f"{self.model}: a {saved['algo']} run has no dynamics model")
        path = found[0].cache_path(datasets)
        if not path.exists():
            raise MobodyError(f"{path}: the run's dynamics model is not in this store")
        return path, task, datasets

    def _run_policy(self, datasets):
        """The run's final policy, deterministic actions, as a host function."""
        import jax
        import jax.numpy as jnp

        from mobody.train import Run

        run = Run.resume(Path(self.model), datasets)
        state, _ = run.trained_state()
        act = jax.jit(lambda obs: run.algo.act(run.config, run.spec, state, obs))
        return lambda obs: np.asarray(act(jnp.asarray(obs, jnp.float32)))

    def _along(self, dynamics, rows, key) -> dict:
        from mobody.dynamics import scoring

        along = scoring.dataset_scores(dynamics, rows, self.horizon, key, self.mode)
        return {
            "transitions": along["transitions"],
            "transitions_checksum": along["transitions_checksum"],
            "one_step_mse": along["one_step"],
            "rollout_mse": along["rollout"],
            "rollout_starts": along["rollout_starts"],
        }

    def _line(self, whose: str, along: dict) -> str:
        return (
            f"along {along['transitions']} new target transitions of {whose}: one-step MSE"
            f" {along['one_step_mse']:.4g}; {self.horizon}-step rollout MSE {along['rollout_mse']:.4g}"
            f" ({along['rollout_starts']} starts; rows {along['transitions_checksum'][:12]})"
        )


def _breakdown_table(parts: dict):
    """`dynamics eval --breakdown`'s table: a row per domain's new rows."""
    from rich.table import Table

    latent_columns = tuple(
        c for c in ("source action encoder", "reconstruction") if c.replace(" ", "_") in parts["target"]
    )
    caption = "; ".join(
        f"{domain}: {part['rows']} rows of {part['policy']} ({part['rows_checksum'][:12]})"
        for domain, part in parts.items()
    )
    table = Table(
        title="Where the one-step error is: next-state MSE, elites' means, on new rows",
        title_justify="left",
        caption=caption,
        caption_justify="left",
    )
    table.add_column("new rows")
    for column in ("model", *latent_columns, "no change"):
        table.add_column(column, justify="right")
    table.add_column("worst dims (MSE)")
    for domain, part in parts.items():
        worst = np.argsort(part["per_dim"])[::-1][:3]
        values = [part["model"], *(part[c.replace(" ", "_")] for c in latent_columns), part["no_change"]]
        table.add_row(
            domain,
            *(f"{value:.4g}" for value in values),
            ", ".join(f"{i} ({part['per_dim'][i]:.3g})" for i in worst),
        )
    return table


def _target_holdout(kind, info, path, datasets, task, preset):
    """(the target rows the model trained on, its held-out target rows): a latent model's target
    holdout; the target rows of a Gaussian model's pooled holdout (None if it holds none)."""
    from mobody.dynamics import gaussian
    from mobody.dynamics.fitting import usable_rows

    source, target = datasets.get("source"), datasets["target"]
    if kind == "latent":
        trained = info.trained_target(target)  # a --target-rows model: its rows only
        if trained is None:
            raise MobodyError(f"{path} was trained on other target data than {task}'s {preset} data")
        return trained, trained.select(np.asarray(info.target_holdout, dtype=np.int64))
    keys = {gaussian.cache_key(info.config, d, target, info.seed) for d in (source, None)}
    if path.name.removeprefix("gaussian-").removesuffix(".msgpack") not in keys:
        raise MobodyError(
            f"{path} was not trained on {task}'s {preset} data (its name is not this data's cache"
            " key; give the directory of the run that trained it)"
        )
    pooled = np.asarray(info.holdout, dtype=np.int64)
    rows = usable_rows(target)[pooled[pooled >= info.source_rows] - info.source_rows]
    return target, (target.select(rows) if len(rows) else None)


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """MOBODY's dynamics model on its own: train, evaluate."""

    command: Union[subcommand(DynamicsTrain, "train"), subcommand(DynamicsEval, "eval")]

    def run(self) -> int:
        return self.command.run()
