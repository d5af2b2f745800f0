"""One training run (`Run`): fresh or resumed from its newest checkpoint that restores; chunks of the
algorithm's compiled steps, the target-domain evaluation, metrics.jsonl, orbax checkpoints and
the final result.

The key of chunk c is `fold_in(key(seed), c)` and evaluation seeds depend on the step only, so a
resumed run reproduces an uninterrupted one exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import resource
import time
import typing
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from mobody.algos.base import Spec
from mobody.algos.registry import ALGORITHMS
from mobody.artifacts import Progress, check_trainable, obtain_models
from mobody.chunks import all_finite, buffers_from, episode_policy, make_chunk, periodic_in_blocks
from mobody.data.dataset import Dataset
from mobody.data.store import atomic_path
from mobody.data.summary import data_level
from mobody.dynamics import latent
from mobody.envs import get_task, normalized_score
from mobody.errors import MobodyError
from mobody.evaluate import VectorRollout
from mobody.locks import exclusive_lock, open_append
from mobody.offline_eval import FQEConfig
from mobody.train.checkpoints import check_resumable, restore_newest, save, saved_timings
from mobody.train.config import TrainConfig, to_jsonable
from mobody.train.datasets import check_batches, describe_datasets, has_latent_model, run_datasets
from mobody.train.loggers import external_logger
from mobody.train.memory import check_fits
from mobody.train.offline import fqe_values, model_values, policy_model_mse
from mobody.train.owned import remove_owned
from mobody.train.rundir import (
    FRESH_TIMINGS,
    RUN_LOCK,
    deferred_interrupt,
    git_revision,
    read_metrics,
    read_run_config,
    saved_run,
)
from mobody.versions import machine, package_versions


def out_of_memory(error: BaseException) -> bool:
    """Whether `error` is the device (XLA) or the host running out of memory."""
    return isinstance(error, MemoryError) or "RESOURCE_EXHAUSTED" in str(error)[:2000]


class TrainingDiverged(MobodyError):
    """A loss or parameter became NaN/inf."""


@dataclasses.dataclass
class RunResult:
    run_dir: Path
    final_score: float
    last5_score: float
    final_returns: list[float]
    evaluations: list[dict]


@dataclasses.dataclass
class Session:
    """A run's training in progress (`Run._open`): its state and step, what its chunks read, and
    what it evaluates and logs with."""

    run: Run
    state: typing.Any
    step: int
    evaluations: list[dict]
    buffers: dict
    models: dict
    chunk_key: jax.Array
    policy: Callable
    evaluator: dict[str, VectorRollout]
    logger: typing.Any
    timings: dict

    def key_at(self, step: int) -> jax.Array:
        """The key of the chunk starting at `step` (so a resumed run repeats an uninterrupted one)."""
        return jax.random.fold_in(self.chunk_key, step)

    def compiled(self, function, *args):
        """`function` (a jitted chunk) compiled for these arguments, the time counted."""
        start = time.perf_counter()
        compiled = function.lower(*args).compile()
        self.timings["compile_seconds"] += time.perf_counter() - start
        return compiled

    def close(self) -> None:
        self.close_parts(self.run, self.evaluator, self.logger)

    @staticmethod
    def close_parts(run: Run, evaluator: dict, logger) -> None:
        for envs in evaluator.values():
            envs.close()
        if run.checkpoints is not None:
            run.checkpoints.close()
        if logger is not None:
            logger.close()


class Run:
    """One training run in a run directory: fresh, or resumed from its last checkpoint."""

    def __init__(
        self,
        run_dir: Path,
        algo_name: str,
        task: str,
        algo_config,
        train_config: TrainConfig,
        datasets: dict[str, Dataset],
        data_info: dict | None = None,
        artifact_progress: Callable[[str], Progress | None] | None = None,
    ):
        """`artifact_progress(label)`: the per-epoch progress callback of each pretrained artifact
        the run trains (none when it is cached)."""
        if algo_name not in ALGORITHMS:
            raise MobodyError(f"unknown algorithm {algo_name!r}; choose from {', '.join(ALGORITHMS)}")
        if train_config.steps < 1 or train_config.eval_every < 1:
            raise MobodyError("steps and eval_every must be at least 1")
        self.run_dir = Path(run_dir)
        self.algo, self.algo_name = ALGORITHMS[algo_name], algo_name
        self.task = get_task(task).name
        algo_config = self.algo.for_task(algo_config, self.task)
        self.config, self.train_config = algo_config, train_config
        datasets = run_datasets(datasets, train_config)
        first = next(iter(datasets.values()))
        self.spec = Spec(first.obs_dim, first.act_dim, train_config.steps, self.task)
        self.datasets = datasets
        check_trainable(self.algo.artifacts(algo_config), datasets)  # e.g. too few rows for a holdout
        check_batches(self.algo.draws(algo_config), datasets)
        check_fits(self.algo, algo_config, self.spec, algo_name)  # refused before anything is written
        for option, wanted in (
            ("model-mse-transitions", train_config.model_mse_transitions),
            ("model-value-horizon", train_config.model_value_horizon),
        ):
            if wanted and not has_latent_model(self.algo, algo_config):
                raise MobodyError(
                    f"--{option}: {algo_name} with this config has no latent dynamics model"
                    " (MOBODY's; not with --mobody.dynamics-model gaussian or --mobody.no-use-rollouts)"
                )
        if train_config.fqe_holdout_fraction and not train_config.fqe_steps:
            raise MobodyError("--fqe-holdout-fraction needs --fqe-steps")
        self.artifact_progress = artifact_progress
        self.data_info = data_info or describe_datasets(datasets)
        self.models_used: dict[str, dict] = {}
        self.made_dir = False
        """Whether mobody made the run directory for this run (`fresh_run_dir`): an out-of-memory
        start removes it then."""
        self.checkpoints: ocp.CheckpointManager | None = None
        """Opened by `run`, after config.json: a directory without one holds nothing else of ours."""

    # config.json
    def resolved_config(self) -> dict:
        return {
            "algo": self.algo_name,
            "task": self.task,
            "algo_config": to_jsonable(self.config),
            "train": to_jsonable(self.train_config),
            "seed": self.train_config.seed,
            "data": self.data_info,
            "versions": package_versions(),
            "machine": machine(),
            "git_revision": git_revision(),
        }

    @classmethod
    def resume(cls, run_dir: Path, datasets: dict[str, Dataset], artifact_progress=None) -> Run:
        saved, algo_config, train_config, datasets = saved_run(run_dir, datasets)
        run = cls(
            run_dir,
            saved["algo"],
            saved["task"],
            algo_config,
            train_config,
            datasets,
            data_info=saved["data"],
            artifact_progress=artifact_progress,
        )
        # every file the run reads back, checked before any work (the lock, a compilation)
        shapes = jax.eval_shape(lambda: run.algo.init(run.config, run.spec, run._keys()[0]))
        check_resumable(run.run_dir, shapes)
        return run

    def create(self) -> None:
        """Write the run directory's config.json (atomically) unless it is there: the run is then
        resumable with `Run.resume` / `mobody train --resume`."""
        config_path = self.run_dir / "config.json"
        if not config_path.exists():
            with atomic_path(config_path) as tmp:
                tmp.write_text(json.dumps(self.resolved_config(), indent=2))

    def _keys(self) -> tuple[jax.Array, jax.Array]:
        """(initialisation key, chunk key) of the run's seed."""
        init_key, chunk_key = jax.random.split(jax.random.PRNGKey(self.train_config.seed))
        return init_key, chunk_key

    def trained_state(self):
        """(state, step) of the run's newest checkpoint, pretrained models attached: the policy a
        finished (or interrupted) run has, for evaluating it elsewhere. Reads only."""
        directory = (self.run_dir / "checkpoints").absolute()
        manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=False))
        try:
            step = manager.latest_step()
            if step is None:
                raise MobodyError(f"{self.run_dir}: no checkpoint to take the policy from")
            template = self.algo.init(self.config, self.spec, self._keys()[0])
            try:
                state = manager.restore(step, args=ocp.args.StandardRestore(template))
            except Exception as error:  # noqa: BLE001 - orbax raises many kinds for a damaged file
                raise MobodyError(
                    f"{directory / str(step)}: does not restore ({type(error).__name__})"
                ) from None
        finally:
            manager.close()
        models = self._models()
        return self.algo.attach(self.config, self.spec, state, models), step

    def run(self, progress: Callable[[int, int, dict], None] | None = None) -> RunResult:
        """Train to the end (from the last checkpoint that restores); one process per run directory.

        `progress(step, total, evaluation)` after every chunk, and once before the first chunk of
        a resumed run, its evaluation marked `"resumed": True` (no training time has passed)."""
        made = not self.run_dir.exists()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fresh = not (self.run_dir / "config.json").exists()
        try:
            with exclusive_lock(self.run_dir / RUN_LOCK, f"run directory {self.run_dir}"):
                return self._run(progress)
        except Exception as error:
            if not out_of_memory(error):
                raise
            if fresh:  # nothing trained: what this run wrote goes, the directory with it if it made it
                remove_owned(self.run_dir, keep=(RUN_LOCK,))
                (self.run_dir / RUN_LOCK).unlink(missing_ok=True)
                if made or self.made_dir:
                    self.run_dir.rmdir()
            raise MobodyError(
                f"{self.algo_name} with these options does not fit in memory ({type(error).__name__});"
                " use smaller batches or networks" + ("" if fresh else f"; the run in {self.run_dir} is kept")
            ) from None

    def _run(self, progress: Callable[[int, int, dict], None] | None) -> RunResult:
        session = self._open()
        try:
            # a resumed run's bar starts where the run is (a finished one shows as finished)
            if progress is not None and session.step > 0 and session.evaluations:
                progress(session.step, self.train_config.steps, session.evaluations[-1] | {"resumed": True})
            if session.step >= self.train_config.steps and (finished := self.saved_result()) is not None:
                return finished  # resuming a finished run: its result, not a second final evaluation
            chunks: dict[tuple[int, bool], Callable] = {}
            while session.step < self.train_config.steps:
                length = self._next_length(session)
                form = (length, periodic_in_blocks(self.algo, self.config, length, session.step))
                if form not in chunks:
                    chunk = make_chunk(self.algo, self.config, self.spec, length, start=session.step)
                    chunks[form] = session.compiled(
                        chunk, session.state, session.buffers, session.models, session.chunk_key
                    )
                start = time.perf_counter()
                new_state, metrics = chunks[form](
                    session.state, session.buffers, session.models, session.key_at(session.step)
                )
                metrics = {k: float(v) for k, v in metrics.items()}
                session.timings["train_seconds"] += time.perf_counter() - start
                self._advance(session, new_state, metrics, length)
                if progress is not None:
                    progress(session.step, self.train_config.steps, session.evaluations[-1])
            return self._finish(
                session.policy, session.state, session.models, session.evaluations, session.timings
            )
        finally:
            session.close()

    def _open(self) -> Session:
        """Everything a training loop of this run needs: config.json written, the checkpoint
        manager open, the newest checkpoint restored (metrics after it dropped), the buffers and
        pretrained models, the evaluation envs, and the step-0 evaluation of a fresh run."""
        self.create()
        self.checkpoints = ocp.CheckpointManager(
            (self.run_dir / "checkpoints").absolute(),
            options=ocp.CheckpointManagerOptions(
                max_to_keep=self.train_config.keep_checkpoints, enable_async_checkpointing=False, create=True
            ),
        )
        train = self.train_config
        key = jax.random.PRNGKey(train.seed)
        init_key, chunk_key = self._keys()
        evaluator: dict[str, VectorRollout] = {}
        logger = None
        try:
            state, step = restore_newest(
                self.checkpoints, self.run_dir, self.algo.init(self.config, self.spec, init_key)
            )
            evaluations = self._read_metrics(upto=step)
            buffers = buffers_from(self.datasets)
            models = self._models()
            buffers = self.algo.setup(self.config, self.spec, buffers, models, jax.random.fold_in(key, 7))
            state = self.algo.attach(self.config, self.spec, state, models)
            policy = episode_policy(self.algo, self.config, self.spec)
            # metric prefix -> envs: the target domain always, the source one with `source_eval`
            evaluator[""] = VectorRollout(self.task, "target", train.eval_episodes)
            if train.source_eval:
                evaluator["source_"] = VectorRollout(self.task, "source", train.eval_episodes)
            logger = external_logger(train.logger, self.run_dir, self.resolved_config())
            timings = saved_timings(self.run_dir, step) if step > 0 else dict(FRESH_TIMINGS)
            session = Session(
                self, state, step, evaluations, buffers, models, chunk_key, policy, evaluator, logger, timings
            )
            if step == 0:
                evaluation = self._evaluate(policy, state, evaluator, 0, timings)
                evaluations.append(self._log(0, {}, evaluation, logger))
            return session
        except BaseException:
            Session.close_parts(self, evaluator, logger)
            raise

    def _models(self) -> dict:
        """The pretrained models the algorithm declares (e.g. MOBODY's dynamics model), from the
        cache or trained once; what the run records of each (`obtain_models`) in `models_used`."""
        models, self.models_used = obtain_models(
            self.algo.artifacts(self.config), self.datasets, self.artifact_progress
        )
        return models

    def _next_length(self, session: Session) -> int:
        """Steps of the next chunk: to the next evaluation, or to the end."""
        return min(self.train_config.eval_every, self.train_config.steps - session.step)

    def _advance(self, session: Session, new_state, metrics: dict[str, float], length: int) -> None:
        """After a chunk of `length` steps: the divergence checks, then evaluation, the metrics
        line and the checkpoint of the new state."""
        step = session.step
        if metrics.get("empty_model_buffer", 0.0) > 0:
            raise TrainingDiverged(
                f"steps {step + 1}-{step + length} sampled an empty model buffer: the last model"
                " refresh kept no rollout row (all filtered as too uncertain, or terminated);"
                " loosen the uncertainty filter or check the dynamics model"
            )
        if not (all(np.isfinite(list(metrics.values()))) and all_finite(new_state)):
            good = self.checkpoints.latest_step()
            where = f"{self.run_dir / 'checkpoints' / str(good)}" if good is not None else "none"
            bad = [k for k, v in metrics.items() if not np.isfinite(v)]
            raise TrainingDiverged(
                f"{self.run_dir}: non-finite {'losses ' + ', '.join(bad) if bad else 'parameters'} in steps"
                f" {step + 1}-{step + length}; last good checkpoint: {where}"
            )
        session.state, session.step = new_state, step + length
        evaluation = self._evaluate(
            session.policy, session.state, session.evaluator, session.step, session.timings
        )
        session.evaluations.append(self._log(session.step, metrics, evaluation, session.logger))
        save(self.checkpoints, self.run_dir, session.step, session.state, session.timings)

    def saved_result(self) -> RunResult | None:
        """The result a finished run wrote (`result.json`), or None: only where the config.json
        beside it holds this run's algorithm, task and configs (seed and steps among them)."""
        try:
            saved = json.loads((self.run_dir / "result.json").read_text())
            evaluations = read_metrics(self.run_dir / "metrics.jsonl")
            config = read_run_config(self.run_dir)
        except (OSError, ValueError, MobodyError):
            return None
        ours = {"algo": self.algo_name, "task": self.task, "algo_config": to_jsonable(self.config)}
        ours = json.loads(json.dumps(ours | {"train": to_jsonable(self.train_config)}))  # as JSON reads
        if not isinstance(saved, dict) or any(config.get(k) != v for k, v in ours.items()):
            return None
        try:
            returns = [float(r) for r in saved["final_returns"]]
            return RunResult(
                self.run_dir, float(saved["final_score"]), float(saved["last5_score"]), returns, evaluations
            )
        except (KeyError, TypeError, ValueError):
            return None

    def _evaluate(self, policy, state, evaluator: dict[str, VectorRollout], step: int, timings: dict):
        start = time.perf_counter()
        evaluation = {}
        for prefix, envs in evaluator.items():
            returns = envs.returns(policy(state), seed=self.train_config.seed + 100 + step)
            evaluation[f"{prefix}eval_return"] = float(np.mean(returns))
            evaluation[f"{prefix}eval_score"] = float(np.mean(normalized_score(self.task, returns)))
        timings["eval_seconds"] += time.perf_counter() - start
        return evaluation

    def _log(self, step: int, metrics: dict, evaluation: dict, logger) -> dict:
        line = {"step": step, **evaluation, **metrics}
        with deferred_interrupt(), open_append(self.run_dir / "metrics.jsonl") as f:
            f.write(json.dumps(line) + "\n")
        if logger is not None:
            logger.log(step, line)
        return line

    def _read_metrics(self, upto: int) -> list[dict]:
        """Metrics of the steps a resumed run keeps; later lines (after the checkpoint) are dropped."""
        path = self.run_dir / "metrics.jsonl"
        if not path.exists():
            return []
        kept = [line for line in read_metrics(path) if line["step"] <= upto] if upto > 0 else []
        with atomic_path(path) as tmp:
            tmp.write_text("".join(json.dumps(line) + "\n" for line in kept))
        return kept

    def _finish(self, policy, state, models: dict, evaluations: list[dict], timings: dict) -> RunResult:
        train = self.train_config
        final_env = VectorRollout(self.task, "target", min(train.final_eval_episodes, 25))
        start = time.perf_counter()
        returns = final_env.returns(
            policy(state),
            seed=train.seed + 1_000_000,
            episodes=train.final_eval_episodes,
        )
        timings["final_eval_seconds"] = time.perf_counter() - start
        final_env.close()
        offline = {}
        act = functools.partial(self.algo.act, self.config, self.spec, state)
        if train.fqe_steps > 0:
            start = time.perf_counter()
            target = self.datasets["target"]
            offline |= fqe_values(act, target, train.fqe_steps, train.fqe_holdout_fraction, train.seed)
            timings["fqe_seconds"] = time.perf_counter() - start
        if train.model_value_horizon > 0:
            start = time.perf_counter()
            dynamics = next(m for m in models.values() if isinstance(m, latent.LatentDynamics))
            discount = FQEConfig().discount
            offline |= model_values(
                act,
                dynamics,
                self.task,
                self.datasets["target"],
                train.model_value_horizon,
                discount,
                train.seed,
            )
            timings["model_value_seconds"] = time.perf_counter() - start
        model_mse = None
        if train.model_mse_transitions > 0:
            model_mse = policy_model_mse(jax.jit(act), models, self.task, train)
            timings["model_mse_seconds"] = model_mse.pop("seconds")
        scores = normalized_score(self.task, returns)
        # the last five evaluations of training (the one at step 0, before any update, only when
        # there is no other)
        trained = [e for e in evaluations if e["step"] > 0] or evaluations
        last5 = [e["eval_score"] for e in trained[-5:]]
        timings["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        result = {
            "algo": self.algo_name,
            "task": self.task,
            "seed": train.seed,
            "steps": train.steps,
            "final_score": float(np.mean(scores)),
            "final_score_std": float(np.std(scores)),
            "last5_score": float(np.mean(last5)),
            "final_returns": [float(r) for r in returns],
            "timings": timings,
            **(
                {"offline_value": offline["fqe"], "fqe_td_loss": offline["fqe_td_loss"]}
                if "fqe" in offline
                else {}
            ),
            **({"offline_values": offline} if offline else {}),
            **({} if model_mse is None else {"model_mse": model_mse}),
            **({"models": self.models_used} if self.models_used else {}),
            "data_levels": {name: data_level(dataset) for name, dataset in self.datasets.items()},
            "machine": machine(),  # where it finished (config.json: where it started)
        }
        with deferred_interrupt(), atomic_path(self.run_dir / "result.json") as tmp:
            tmp.write_text(json.dumps(result, indent=2))
        return RunResult(
            self.run_dir, result["final_score"], result["last5_score"], result["final_returns"], evaluations
        )
