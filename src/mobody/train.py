"""The training engine shared by every offline algorithm.

Source and target buffers live on device; every step samples the algorithm's `draws` (e.g. 128
source + 128 target rows) inside one jitted `lax.scan` over `chunk` steps, so a chunk is one
dispatch and one host sync. Between chunks: a finiteness check (NaN guard), evaluation in the
**target** domain (vectorised envs, jitted deterministic policy), a metrics line and an orbax
checkpoint. The key of chunk c is `fold_in(key(seed), c)` and evaluation seeds depend on the step
only, so a resumed run reproduces an uninterrupted one exactly.

A run directory holds `config.json` (resolved configs, seed, data checksums, package versions,
git revision), `metrics.jsonl`, `checkpoints/` and, at the end, `result.json`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import math
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import typing
from collections.abc import Callable
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from mobody.algos import ALGORITHMS
from mobody.algos.base import Spec
from mobody.algos.protocol import from_module
from mobody.artifacts import Progress, check_trainable, obtain_models
from mobody.checks import Checked
from mobody.data.dataset import Dataset
from mobody.data.store import atomic_path, read_json_object
from mobody.envs import get_task, normalized_score
from mobody.errors import MobodyError
from mobody.evaluate import EpisodePolicy, VectorRollout
from mobody.locks import exclusive_lock
from mobody.versions import package_versions

log = logging.getLogger(__name__)

BUFFER_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals")


@dataclasses.dataclass(frozen=True)
class TrainConfig(Checked):
    steps: int = 1_000_000
    """Gradient steps."""
    eval_every: int = 5_000
    """Evaluate (and checkpoint) every this many steps; also the length of one compiled chunk."""
    eval_episodes: int = 10
    """Target-domain episodes per evaluation."""
    final_eval_episodes: int = 50
    """Episodes of the final evaluation (their returns are saved)."""
    seed: int = 0
    """Seed of initialisation, sampling and evaluation."""
    keep_checkpoints: int = 2
    """Checkpoints kept in the run directory."""
    source_eval: bool = False
    """Also evaluate in the source domain at every evaluation (`source_eval_return`,
    `source_eval_score` in metrics.jsonl; the score uses the task's reference returns too)."""
    logger: typing.Literal["none", "tensorboard", "wandb"] = "none"
    """Also log metrics to TensorBoard (tensorboardX) or Weights & Biases."""
    fqe_steps: int = 0
    """Fitted-Q evaluation of the final policy on the target data, this many steps
    (`offline_value` in result.json: a value from data alone, for offline model selection)."""
    target_rows: int | None = None
    """Train on the first this many target transitions only (the paper's target-data-size
    table; None: all of them). Pretrained models are trained on the same rows."""
    model_mse_transitions: int = 0
    """At the end, collect this many target-domain transitions with the final policy and record
    the dynamics model's MSE along them (`model_mse` in result.json: the paper's Table 3 measure;
    algorithms with MOBODY's latent model only)."""
    model_mse_horizon: int = 5
    """Rollout length of that MSE (the model stepped open-loop with the policy's actions)."""


COUNT_OPTIONS = ("steps", "eval_every", "eval_episodes", "final_eval_episodes")
"""The TrainConfig counts `mobody train` and `mobody bench run` take as options."""


@dataclasses.dataclass(frozen=True)
class Preset:
    """`mobody train --preset`: how the algorithm config is shrunk, the training settings, the data."""

    smoke: bool
    """Apply the algorithm's `smoke` hook (tiny networks and phases)."""
    train: TrainConfig
    data: str
    """Dataset preset built when the task has none (`mobody data make --preset`)."""

    def algo_config(self, algo, config):
        """The algorithm config a run of this preset trains: with `smoke`, the algorithm's smoke
        config, except that every option given (a field that differs from the default config,
        nested configs field by field) keeps its given value."""
        if not self.smoke:
            return config
        default = algo.Config()
        return given_over(algo.smoke(default), default, config)

    def train_config(self, seed: int, **counts: int | None) -> TrainConfig:
        """The preset's training settings with this seed and the counts that are given (steps,
        eval_every, eval_episodes, final_eval_episodes; None keeps the preset's)."""
        given = {name: value for name, value in counts.items() if value is not None}
        if any(value < 1 for value in given.values()):
            raise MobodyError("steps, eval_every and episode counts must be at least 1")
        return dataclasses.replace(self.train, seed=seed, **given)


def given_over(base, default, given):
    """`base` with each field in which `given` differs from `default` taken from `given`
    (nested dataclass configs compared field by field)."""
    changes = {}
    for field in dataclasses.fields(given):
        if not field.init:
            continue
        value, unchanged, into = (getattr(c, field.name) for c in (given, default, base))
        configs = (value, unchanged, into)
        nested = all(dataclasses.is_dataclass(c) and not isinstance(c, type) for c in configs)
        if nested and type(value) is type(unchanged) is type(into):
            changes[field.name] = given_over(into, unchanged, value)
        elif value != unchanged:
            changes[field.name] = value
    return dataclasses.replace(base, **changes)


PRESETS: dict[str, Preset] = {
    "default": Preset(False, TrainConfig(), "medium"),
    "smoke": Preset(
        True, TrainConfig(steps=200, eval_every=100, eval_episodes=2, final_eval_episodes=2), "smoke"
    ),
}


class TrainingDiverged(MobodyError):
    """A loss or parameter became NaN/inf."""


@dataclasses.dataclass
class RunResult:
    run_dir: Path
    final_score: float
    last5_score: float
    final_returns: list[float]
    evaluations: list[dict]


def buffers_from(datasets: dict[str, Dataset]) -> dict[str, dict[str, jax.Array]]:
    """Device arrays of each named dataset (terminals as float 0/1), with
    `next_observation_missing` (float 0/1; 1 where a terminal row's next observation is a
    placeholder) for the learners that must not read those rows' next observations."""
    buffers = {}
    for name, dataset in datasets.items():
        arrays = {field: getattr(dataset, field) for field in BUFFER_FIELDS}
        arrays["terminals"] = arrays["terminals"].astype(np.float32)
        missing = dataset.next_observation_missing
        arrays["next_observation_missing"] = (
            np.zeros(len(dataset), np.float32) if missing is None else missing.astype(np.float32)
        )
        buffers[name] = {k: jnp.asarray(v) for k, v in arrays.items()}
    return buffers


def make_step(algo, config, spec: Spec) -> Callable:
    """(state, buffers, key) -> (state, metrics): sample the algorithm's draws, update once."""
    algo = from_module(algo, required=("draws", "update"))
    draws = algo.draws(config)

    def sample(buffers, key):
        keys = jax.random.split(key, len(draws))
        batch = {}
        for k, (name, (buffer, size, *window)) in zip(keys, draws.items(), strict=True):
            arrays = buffers[buffer]
            rows = jax.random.randint(k, (size,), 0, arrays["rewards"].shape[0])
            if window:
                batch[name] = windows_at(arrays, rows, window[0])
            else:
                batch[name] = {field: array[rows] for field, array in arrays.items()}
        return batch

    def step(state, buffers, key):
        sample_key, update_key = jax.random.split(key)
        return algo.update(config, spec, state, sample(buffers, sample_key), update_key)

    return step


def windows_at(arrays: dict, starts: jax.Array, length: int) -> dict:
    """The windows of `length` consecutive rows from each start, cut at the end of the start's
    episode (`arrays["episode_last"]`, the index of its last row): every field (rows, length, ...)
    and `mask` (rows, length), 1 on rows of the episode, 0 on the padding after its end (which
    repeats the episode's last row)."""
    last = arrays["episode_last"][starts][:, None]
    index = starts[:, None] + jnp.arange(length)
    mask = index <= last
    index = jnp.minimum(index, last)
    return {field: array[index] for field, array in arrays.items()} | {"mask": mask.astype(jnp.float32)}


def periodic_in_blocks(algo, config, length: int, start: int) -> bool:
    """Whether a chunk of `length` steps from step `start` runs its periodic phase structurally,
    once per block of `period` steps: only when the period divides both (else the chunk would
    refresh at its start, off the period's grid). Chunks of one length compile to two programs."""
    period = from_module(algo, required=("draws", "update")).period(config)
    return period is not None and length % period == 0 and start % period == 0


def make_chunk(
    algo,
    config,
    spec: Spec,
    length: int,
    jit: bool = True,
    seed_axis: str | None = None,
    start: int = 0,
) -> Callable:
    """jit(state, buffers, models, key) -> (state, mean metrics): `length` scanned steps, the i-th
    with key `split(key, length)[i]` (so a chunk equals the same steps done one by one);
    `jit=False` gives the function itself (`SeedGroup` vmaps it over seeds, under the vmap axis
    name `seed_axis`: every seed is at the same step, so whether the periodic phase is due is
    taken once for all of them, and stays a branch instead of becoming a select that would run
    the periodic phase at every step).

    An algorithm with a periodic phase (`period(config)` steps apart, e.g. MOBODY's model
    rollouts) gets `periodic(config, spec, state, buffers, models, key)` before every step whose
    index is a multiple of the period: structurally (a scan of [periodic; inner scan]) when the
    period divides the chunk's length and its first step `start` (`periodic_in_blocks`), else by a
    per-step `lax.cond`.
    """
    algo = from_module(algo, required=("draws", "update"))
    step = make_step(algo, config, spec)
    period = algo.period(config)

    def plain(state, buffers, keys):
        def body(state, step_key):
            return step(state, buffers, step_key)

        return jax.lax.scan(body, state, keys)

    def chunk(state, buffers, models, key):
        keys = jax.random.split(key, length)
        if period is None:
            state, metrics = plain(state, buffers, keys)
        elif periodic_in_blocks(algo, config, length, start):

            def block(state, block_keys):
                periodic_key = jax.random.fold_in(block_keys[0], 1)
                state = algo.periodic(config, spec, state, buffers, models, periodic_key)
                return plain(state, buffers, block_keys)

            state, metrics = jax.lax.scan(
                block, state, keys.reshape(length // period, period, *keys.shape[1:])
            )
            metrics = jax.tree.map(lambda m: m.reshape(length, *m.shape[2:]), metrics)
        else:

            def body(state, step_key):
                due = (algo.step_count(state) % period) == 0
                if seed_axis is not None:  # the same for every seed: unbatched, a real branch
                    due = jax.lax.pmax(due.astype(jnp.int32), seed_axis) > 0
                periodic_key = jax.random.fold_in(step_key, 1)
                state = jax.lax.cond(
                    due,
                    lambda s: algo.periodic(config, spec, s, buffers, models, periodic_key),
                    lambda s: s,
                    state,
                )
                return step(state, buffers, step_key)

            state, metrics = jax.lax.scan(body, state, keys)
        return state, jax.tree.map(jnp.mean, metrics)

    return jax.jit(chunk) if jit else chunk


def episode_policy(algo, config, spec: Spec) -> Callable:
    """state -> the `EpisodePolicy` evaluation runs: the algorithm's `episode_start` and
    `act_in_episode` hooks, each jitted once (a context such as a Decision Transformer's last
    steps stays on the device between calls; for the others it is empty and `act` decides)."""
    algo = from_module(algo)
    start = jax.jit(lambda state, obs: algo.episode_start(config, spec, state, obs))
    step = jax.jit(
        lambda state, context, obs, rewards: algo.act_in_episode(config, spec, state, context, obs, rewards)
    )
    return lambda state: EpisodePolicy(state, start, step)


def run_datasets(datasets: dict[str, Dataset], train: TrainConfig) -> dict[str, Dataset]:
    """The datasets a run trains on: the pair it was given, the target cut to its first
    `target_rows` (idempotent: a cut pair is returned as it is)."""
    rows = train.target_rows
    target = datasets.get("target")
    if rows is None or target is None or len(target) == rows:
        return datasets
    if rows > len(target):
        raise MobodyError(f"--target-rows {rows}: the target dataset has only {len(target)} transitions")
    return dict(datasets) | {"target": target.first(rows)}


def describe_datasets(datasets: dict[str, Dataset]) -> dict:
    """What config.json records of each dataset: checksum (hashes every array), size, store path."""
    described = {}
    for name, d in datasets.items():
        described[name] = {"checksum": d.checksum(), "size": len(d), "path": d.metadata.get("path")}
        if "first_rows" in d.metadata:  # `target_rows`: the first rows of the file at `path`
            described[name]["first_rows_of"] = d.metadata["first_rows"][1]
    return described


def has_latent_model(algo, config) -> bool:
    """Whether the algorithm with this config trains on MOBODY's latent dynamics model."""
    from mobody.dynamics.latent import LatentArtifact

    return any(isinstance(a, LatentArtifact) for a in algo.artifacts(config).values())


def all_finite(tree) -> bool:
    leaves = [
        jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return bool(jnp.all(jnp.stack(leaves))) if leaves else True


# --- configs to and from JSON ---


def to_jsonable(config) -> dict:
    return dataclasses.asdict(config)


def from_dict(cls, values: dict):
    """Rebuild a (nested) frozen config dataclass from `dataclasses.asdict` output."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in values:
            continue
        value, hint = values[field.name], hints[field.name]
        if dataclasses.is_dataclass(hint):
            value = from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[field.name] = value
    return cls(**kwargs)


def git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def read_run_config(run_dir: str | os.PathLike) -> dict:
    """A run directory's config.json, checked: one-line MobodyErrors name the file when it is
    missing, not JSON (a partial write, an editor), or lacks what a run records."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise MobodyError(f"{run_dir}: not a run directory (no config.json)")
    saved = read_json_object(path, "config.json")
    missing = [k for k in ("algo", "task", "algo_config", "train", "data") if k not in saved]
    if missing:
        raise MobodyError(f"{path}: not a mobody run config (missing {', '.join(missing)})")
    if saved["algo"] not in ALGORITHMS:
        raise MobodyError(f"{path}: unknown algorithm {saved['algo']!r}")
    if not isinstance(saved["data"], dict):
        raise MobodyError(f"{path}: damaged 'data' entry")
    return saved


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The lines of a metrics.jsonl. A torn last line (the process died while writing it) is
    dropped; a damaged line anywhere else is a MobodyError naming the file and line."""
    lines = Path(path).read_text(errors="replace").splitlines()
    entries = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
            if not isinstance(entry, dict) or not isinstance(entry.get("step"), int):
                raise ValueError("no integer 'step'")
        except ValueError as error:
            if number == len(lines):
                log.warning("%s: dropped a torn last line", path)
                break
            raise MobodyError(f"{path}: line {number} is damaged ({error})") from None
        entries.append(entry)
    return entries


@contextlib.contextmanager
def deferred_interrupt():
    """Hold back SIGINT (Ctrl-C) while a file is written, then raise it: the write is never torn
    and orbax never sees the interrupt in its threads. Outside the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread() or (
        signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # a process told to ignore Ctrl-C
    ):
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda number, frame: caught.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def _warn(message: str) -> None:
    print(f"mobody: warning: {message}", file=sys.stderr)


# --- the run ---


@dataclasses.dataclass
class _Session:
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
        if train_config.model_mse_transitions and not has_latent_model(self.algo, algo_config):
            raise MobodyError(
                f"--model-mse-transitions: {algo_name} with this config has no latent dynamics model"
                " (MOBODY's; not with --mobody.dynamics-model gaussian or --mobody.no-use-rollouts)"
            )
        self.artifact_progress = artifact_progress
        self.data_info = data_info or describe_datasets(datasets)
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
            "git_revision": git_revision(),
        }

    @classmethod
    def resume(cls, run_dir: Path, datasets: dict[str, Dataset], artifact_progress=None) -> Run:
        saved = read_run_config(run_dir)
        config_path = Path(run_dir) / "config.json"
        algo = ALGORITHMS[saved["algo"]]
        try:
            algo_config = from_dict(algo.Config, saved["algo_config"])
            train_config = from_dict(TrainConfig, saved["train"])
        except (TypeError, ValueError, AttributeError, MobodyError) as error:
            raise MobodyError(f"{config_path}: damaged configs ({error})") from None
        datasets = run_datasets(datasets, train_config)
        for name, dataset in datasets.items():
            if dataset.checksum() != saved["data"].get(name, {}).get("checksum"):
                raise MobodyError(f"{run_dir}: the {name} dataset changed since the run started (checksum)")
        return cls(
            run_dir,
            saved["algo"],
            saved["task"],
            algo_config,
            train_config,
            datasets,
            data_info=saved["data"],
            artifact_progress=artifact_progress,
        )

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
        models = obtain_models(self.algo.artifacts(self.config), self.datasets, self.artifact_progress)
        return self.algo.attach(self.config, self.spec, state, models), step

    def run(self, progress: Callable[[int, int, dict], None] | None = None) -> RunResult:
        """Train to the end (from the last checkpoint that restores); one process per run directory.

        `progress(step, total, evaluation)` after every chunk, and once before the first chunk of
        a resumed run, its evaluation marked `"resumed": True` (no training time has passed)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with exclusive_lock(self.run_dir / RUN_LOCK, f"run directory {self.run_dir}"):
            return self._run(progress)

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

    def _open(self) -> _Session:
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
            state, step = self._restore(self.algo.init(self.config, self.spec, init_key))
            evaluations = self._read_metrics(upto=step)
            buffers = buffers_from(self.datasets)
            # pretrained artifacts (e.g. MOBODY's dynamics model): from the cache or trained once
            models = obtain_models(self.algo.artifacts(self.config), self.datasets, self.artifact_progress)
            buffers = self.algo.setup(self.config, self.spec, buffers, models, jax.random.fold_in(key, 7))
            state = self.algo.attach(self.config, self.spec, state, models)
            policy = episode_policy(self.algo, self.config, self.spec)
            # metric prefix -> envs: the target domain always, the source one with `source_eval`
            evaluator[""] = VectorRollout(self.task, "target", train.eval_episodes)
            if train.source_eval:
                evaluator["source_"] = VectorRollout(self.task, "source", train.eval_episodes)
            logger = _external_logger(train.logger, self.run_dir, self.resolved_config())
            timings = self._saved_timings(step) if step > 0 else dict(FRESH_TIMINGS)
            session = _Session(
                self, state, step, evaluations, buffers, models, chunk_key, policy, evaluator, logger, timings
            )
            if step == 0:
                evaluation = self._evaluate(policy, state, evaluator, 0, timings)
                evaluations.append(self._log(0, {}, evaluation, logger))
            return session
        except BaseException:
            _Session.close_parts(self, evaluator, logger)
            raise

    def _next_length(self, session: _Session) -> int:
        """Steps of the next chunk: to the next evaluation, or to the end."""
        return min(self.train_config.eval_every, self.train_config.steps - session.step)

    def _advance(self, session: _Session, new_state, metrics: dict[str, float], length: int) -> None:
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
        with deferred_interrupt():  # a Ctrl-C waits for the checkpoint to be whole
            self.checkpoints.save(session.step, args=ocp.args.StandardSave(session.state))
            with atomic_path(self.run_dir / TIMINGS_FILE) as tmp:
                kept = {k: v for k, v in session.timings.items() if k in FRESH_TIMINGS}
                tmp.write_text(json.dumps({"step": session.step, **kept}))

    def _saved_timings(self, step: int) -> dict:
        """The time spent up to checkpoint `step` (`timings.json`, written with every checkpoint),
        so that a resumed run's result counts every session's seconds; zeros where it does not
        read or belongs to another step (a checkpoint set aside, a kill between the two writes)."""
        try:
            saved = json.loads((self.run_dir / TIMINGS_FILE).read_text())
        except (OSError, ValueError):
            return dict(FRESH_TIMINGS)
        if not isinstance(saved, dict) or saved.get("step") != step:
            return dict(FRESH_TIMINGS)
        kept = {k: float(saved[k]) for k in FRESH_TIMINGS if isinstance(saved.get(k), int | float)}
        return dict(FRESH_TIMINGS) | {k: v for k, v in kept.items() if math.isfinite(v)}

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

    def _restore(self, state):
        """(state, step) of the newest checkpoint that restores. One that does not is either
        damaged (truncated, edited: its files do not read) or of another layout (saved by code
        whose state had other fields or shapes). A damaged one is moved to `corrupt-checkpoints/`
        with a warning and the one before is used; when none is left, training starts again from
        step 0 (it reproduces the lost steps exactly). Another layout is never touched: the run
        is refused, naming the versions that started it."""
        steps = sorted(self.checkpoints.all_steps(), reverse=True)
        damaged = []
        for step in steps:
            try:
                restored = self.checkpoints.restore(step, args=ocp.args.StandardRestore(state))
            except Exception as error:  # noqa: BLE001 - orbax raises many kinds for a damaged file
                if self._other_layout(step, state):
                    started = read_run_config(self.run_dir).get("versions", {})
                    raise MobodyError(
                        f"{self.run_dir / 'checkpoints' / str(step)}: saved with another state layout"
                        f" than this code's (the run was started with mobody {started.get('mobody', '?')});"
                        " resume it with that version"
                    ) from None
                damaged.append((step, error))
                continue
            self._set_aside_all(damaged)
            return restored, step
        if damaged:
            self._set_aside_all(damaged)
            _warn(f"no checkpoint of {self.run_dir} restores; training again from step 0")
        return state, 0

    def _other_layout(self, step: int, state) -> bool:
        """Whether checkpoint `step` reads as a state of other fields or shapes (False when its
        metadata itself does not read: that is damage)."""
        try:
            saved = {
                (leaf.name, tuple(leaf.shape))
                for leaf in jax.tree.leaves(self.checkpoints.item_metadata(step))
            }
        except Exception:  # noqa: BLE001
            return False
        flat = jax.tree_util.tree_flatten_with_path(flax.serialization.to_state_dict(state))[0]
        ours = {(".".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path), tuple(np.shape(leaf)))
                for path, leaf in flat}  # fmt: skip
        return saved != ours

    def _set_aside_all(self, failed: list) -> None:
        for bad_step, error in failed:
            self._set_aside(bad_step, error)
        if failed:
            self.checkpoints.reload()

    def _set_aside(self, step: int, error: Exception) -> None:
        bad = self.run_dir / "checkpoints" / str(step)
        aside = self.run_dir / "corrupt-checkpoints" / f"{step}-{int(time.time())}"
        aside.parent.mkdir(exist_ok=True)
        if bad.exists():
            bad.rename(aside)
        _warn(f"checkpoint {bad} does not restore ({type(error).__name__}); moved to {aside}")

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
        with deferred_interrupt(), open(self.run_dir / "metrics.jsonl", "a") as f:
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
        offline = None
        if train.fqe_steps > 0:
            from mobody.offline_eval import FQEConfig, fqe_value

            start = time.perf_counter()
            act = functools.partial(self.algo.act, self.config, self.spec, state)
            rows = buffers_from({"target": self.datasets["target"]})["target"]
            offline = fqe_value(act, rows, FQEConfig(steps=train.fqe_steps, seed=train.seed))
            timings["fqe_seconds"] = time.perf_counter() - start
        model_mse = None
        if train.model_mse_transitions > 0:
            model_mse = self._model_mse(state, models)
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
                {}
                if offline is None
                else {"offline_value": offline["value"], "fqe_td_loss": offline["td_loss"]}
            ),
            **({} if model_mse is None else {"model_mse": model_mse}),
        }
        with deferred_interrupt(), atomic_path(self.run_dir / "result.json") as tmp:
            tmp.write_text(json.dumps(result, indent=2))
        return RunResult(
            self.run_dir, result["final_score"], result["last5_score"], result["final_returns"], evaluations
        )

    def _model_mse(self, state, models: dict) -> dict:
        """The latent dynamics model's MSE along target transitions of the final policy."""
        from mobody.dynamics import latent

        start = time.perf_counter()
        train = self.train_config
        dynamics = next(m for m in models.values() if isinstance(m, latent.LatentDynamics))
        act = jax.jit(functools.partial(self.algo.act, self.config, self.spec, state))
        policy = lambda obs: np.asarray(act(jnp.asarray(obs, jnp.float32)))  # noqa: E731
        key = jax.random.PRNGKey(train.seed + 2_000_000)
        along = latent.policy_mse(
            dynamics, self.task, policy, train.model_mse_transitions, train.model_mse_horizon, key,
            seed=train.seed + 2_000_000,
        )  # fmt: skip
        return along | {"seconds": time.perf_counter() - start}


class SeedGroup:
    """Runs that differ only in their seed, trained as one program: every chunk is the algorithm's
    chunk vmapped over the seeds (one compilation and one dispatch for all of them, what fills a
    GPU), after which each run evaluates, logs and checkpoints its own state in its own run
    directory, as it would alone. A resumed group first brings any seed that is a chunk behind
    (a kill between two seeds' checkpoints) up to the others, on its own.

    The results equal separate runs' to float rounding, not bit for bit: XLA's batched kernels
    sum in another order (about 1e-7 per step, which training can amplify). Configs may differ in
    their `*_seed` fields (per-seed pretrained models: the models are vmapped too).
    """

    def __init__(self, runs: list[Run]):
        if not runs:
            raise MobodyError("a seed group needs at least one run")
        first = runs[0]
        for run in runs[1:]:
            same = (run.algo_name, run.task) == (first.algo_name, first.task)
            same = same and _without_seeds(run.config) == _without_seeds(first.config)
            same = same and dataclasses.replace(run.train_config, seed=0) == dataclasses.replace(
                first.train_config, seed=0
            )
            if not same:
                raise MobodyError(
                    f"{run.run_dir} and {first.run_dir} differ in more than their seed: not one group"
                )
            shapes = {n: (len(d), d.obs_dim) for n, d in run.datasets.items()}
            if shapes != {n: (len(d), d.obs_dim) for n, d in first.datasets.items()}:
                raise MobodyError(f"{run.run_dir} and {first.run_dir} train on datasets of other sizes")
        seeds = [run.train_config.seed for run in runs]
        if len(set(seeds)) != len(seeds):
            raise MobodyError(f"a seed group names a seed twice: {seeds}")
        self.runs = runs

    def run(self, progress: Callable[[int, int, dict], None] | None = None) -> list[RunResult]:
        with contextlib.ExitStack() as stack:
            for run in self.runs:
                run.run_dir.mkdir(parents=True, exist_ok=True)
                stack.enter_context(exclusive_lock(run.run_dir / RUN_LOCK, f"run directory {run.run_dir}"))
            sessions: list[_Session] = []
            try:
                for run in self.runs:
                    sessions.append(run._open())
                return self._train(sessions, progress)
            finally:
                for session in sessions:
                    session.close()

    def _train(self, sessions: list[_Session], progress) -> list[RunResult]:
        first, train = self.runs[0], self.runs[0].train_config
        if all(session.step >= train.steps for session in sessions):
            finished = [run.saved_result() for run in self.runs]
            if all(result is not None for result in finished):
                return finished  # a finished group resumed: its results, not second final evaluations
        ahead = max(session.step for session in sessions)
        for run, session in zip(self.runs, sessions, strict=True):
            while session.step < ahead:  # a seed left a chunk behind: it catches up alone
                length = min(run._next_length(session), ahead - session.step)
                chunk = session.compiled(
                    make_chunk(run.algo, run.config, run.spec, length, start=session.step),
                    session.state, session.buffers, session.models, session.chunk_key,
                )  # fmt: skip
                new_state, metrics = chunk(
                    session.state, session.buffers, session.models, session.key_at(session.step)
                )
                run._advance(session, new_state, {k: float(v) for k, v in metrics.items()}, length)
        buffers, buffer_axes = _stack_shared([session.buffers for session in sessions])
        models = _stack([session.models for session in sessions])
        for session in sessions:  # one copy of the rows, not one per seed
            session.buffers = None
        chunks: dict[tuple[int, bool], Callable] = {}
        n = len(sessions)

        def report(**marks):
            scores = [session.evaluations[-1]["eval_score"] for session in sessions]
            progress(sessions[0].step, train.steps, {"eval_score": float(np.mean(scores)), **marks})

        if progress is not None and sessions[0].step > 0 and all(s.evaluations for s in sessions):
            report(resumed=True)  # the bar starts where the seeds are
        while sessions[0].step < train.steps:
            length = first._next_length(sessions[0])
            states = _stack([session.state for session in sessions])
            keys = jnp.stack([session.key_at(session.step) for session in sessions])
            step = sessions[0].step
            form = (length, periodic_in_blocks(first.algo, first.config, length, step))
            if form not in chunks:
                chunk = make_chunk(
                    first.algo, first.config, first.spec, length, jit=False, seed_axis="seeds", start=step
                )
                vmapped = jax.jit(jax.vmap(chunk, in_axes=(0, buffer_axes, 0, 0), axis_name="seeds"))
                chunks[form] = sessions[0].compiled(vmapped, states, buffers, models, keys)
            start = time.perf_counter()
            new_states, metrics = chunks[form](states, buffers, models, keys)
            metrics = jax.tree.map(np.asarray, metrics)
            elapsed = time.perf_counter() - start
            for i, (run, session) in enumerate(zip(self.runs, sessions, strict=True)):
                session.timings["train_seconds"] += elapsed
                session.timings["vmapped_seeds"] = n
                state = jax.tree.map(lambda x, i=i: x[i], new_states)
                run._advance(session, state, {k: float(v[i]) for k, v in metrics.items()}, length)
            if progress is not None:
                report()
        return [
            run._finish(session.policy, session.state, session.models, session.evaluations, session.timings)
            for run, session in zip(self.runs, sessions, strict=True)
        ]


def _without_seeds(config):
    """The config with every `*_seed` field (a pretrained artifact's seed) at 0."""
    changes = {f.name: 0 for f in dataclasses.fields(config) if f.name.endswith("_seed")}
    return dataclasses.replace(config, **changes)


def _stack(trees: list):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _stack_shared(trees: list) -> tuple[typing.Any, typing.Any]:
    """(tree, vmap axes): a leaf equal in every tree (the datasets, unless a seed's setup changed
    it, as DARA's relabelled rewards) stays one array (axis None); the others are stacked over the
    seeds (axis 0)."""
    leaves = [jax.tree.leaves(tree) for tree in trees]
    treedef = jax.tree.structure(trees[0])
    merged, axes = [], []

    def same(a, b) -> bool:
        return a is b or (a.shape == b.shape and a.dtype == b.dtype and bool(jnp.array_equal(a, b)))

    for column in zip(*leaves, strict=True):
        if all(same(leaf, column[0]) for leaf in column):
            merged.append(column[0])
            axes.append(None)
        else:
            merged.append(jnp.stack(column))
            axes.append(0)
    return jax.tree.unflatten(treedef, merged), jax.tree.unflatten(treedef, axes)


LOGGER_PACKAGES = {
    "tensorboard": ("tensorboardX", "TensorBoard logging needs tensorboardX: pip install 'mobody[wandb]'"),
    "wandb": ("wandb", "W&B logging needs wandb: pip install 'mobody[wandb]'"),
}
"""The package each `--logger` needs, and the error when it is missing."""


def check_logger(kind: str) -> None:
    """Refuse a `--logger` whose package is missing (before any run directory is written)."""
    import importlib.util

    if kind in LOGGER_PACKAGES and importlib.util.find_spec(LOGGER_PACKAGES[kind][0]) is None:
        raise MobodyError(LOGGER_PACKAGES[kind][1])


class _TensorBoard:
    def __init__(self, run_dir: Path):
        check_logger("tensorboard")
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, step: int, values: dict) -> None:
        for k, v in values.items():
            if k != "step" and isinstance(v, float):
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        self.writer.close()


class _WandB:
    def __init__(self, run_dir: Path, config: dict):
        check_logger("wandb")
        import wandb

        self.run = wandb.init(project="mobody", config=config, dir=str(run_dir), name=run_dir.name)

    def log(self, step: int, values: dict) -> None:
        self.run.log({k: v for k, v in values.items() if k != "step"}, step=step)

    def close(self) -> None:
        self.run.finish()


def _external_logger(kind: str, run_dir: Path, config: dict):
    if kind == "tensorboard":
        return _TensorBoard(run_dir)
    if kind == "wandb":
        return _WandB(run_dir, config)
    return None


RUN_LOCK = ".lock"
"""A run directory's lock file: one process trains in a run directory at a time."""

TIMINGS_FILE = "timings.json"
"""A run's seconds so far, written with every checkpoint (a resumed run adds to them)."""

FRESH_TIMINGS = {"train_seconds": 0.0, "eval_seconds": 0.0, "compile_seconds": 0.0}

RUN_ENTRIES = frozenset(
    {
        "config.json",
        "metrics.jsonl",
        "result.json",
        TIMINGS_FILE,
        "checkpoints",
        "corrupt-checkpoints",
        "tensorboard",
        "wandb",
        RUN_LOCK,
    }
)
"""What a run directory holds: `fresh_run_dir(..., overwrite=True)` removes these and nothing else."""

RUN_SUBDIR_ENTRIES = {
    "checkpoints": re.compile(r"\d+(\.orbax-checkpoint-tmp.*)?"),  # a step, or orbax's unfinished one
    "corrupt-checkpoints": re.compile(r"\d+-\d+"),  # <step>-<time> (`Run._set_aside`)
    "tensorboard": re.compile(r"events\.out\.tfevents\..*"),
}
"""The names a run writes inside its subdirectories: anything else there is the user's, and an
--overwrite that would remove it is refused."""


_RUN_TEMPORARY = re.compile(r"\.(config\.json|metrics\.jsonl|result\.json|timings\.json)\.[^/]*\.tmp")
"""`atomic_path`'s temporary file of a run file it writes, left by a kill before its rename."""


def _foreign_entries(path: Path) -> list[str]:
    """What in run directory `path` a run does not write (relative names)."""
    foreign = [
        entry.name
        for entry in path.iterdir()
        if entry.name not in RUN_ENTRIES and not (_RUN_TEMPORARY.fullmatch(entry.name) and entry.is_file())
    ]
    for name, pattern in RUN_SUBDIR_ENTRIES.items():
        inside = path / name
        if inside.is_symlink() or (inside.exists() and not inside.is_dir()):
            foreign.append(name)
        elif inside.is_dir():
            foreign += [f"{name}/{e.name}" for e in inside.iterdir() if not pattern.fullmatch(e.name)]
    return sorted(foreign)


def _is_run_config(path: Path) -> bool:
    """A config.json that mobody wrote (`Run.resolved_config`), not any file of that name."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(saved, dict) and {"algo", "task", "algo_config", "train"} <= set(saved)


def check_run_dir(path: Path, overwrite: bool) -> bool:
    """Refuse `path` as a new run's directory unless it is absent (and can be made), empty, or
    (with `overwrite`) a previous run; whether there is a previous run to remove. Leaves nothing
    behind (an absent path's parent is probed with a directory made and removed at once)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise MobodyError(f"{path} is a file, not a run directory")
    if not path.exists():  # made only after the data is built: refuse now what could not be made
        parent = next(p for p in path.absolute().parents if p.exists())
        try:  # a directory made and removed at once: permissions, read-only and special file systems
            os.rmdir(tempfile.mkdtemp(prefix=".mobody-probe-", dir=parent))
        except OSError as error:
            raise MobodyError(
                f"{path} cannot be made: {parent} is not a writable directory ({error.strerror})"
            ) from None
    if path.exists() and any(entry.name != RUN_LOCK for entry in path.iterdir()):
        foreign = _foreign_entries(path)
        if foreign or not _is_run_config(path / "config.json"):
            shown = ", ".join(foreign[:5]) or "no mobody config.json"
            raise MobodyError(
                f"{path} is not a mobody run directory ({shown}); mobody writes runs only into an empty"
                " or new directory, or replaces a run (--overwrite): choose another --out"
            )
        if not overwrite:
            raise MobodyError(f"{path} already holds a run; use --resume {path} to continue or --overwrite")
        return True
    return False


def fresh_run_dir(path: Path, overwrite: bool) -> Path:
    """`path`, empty or absent, for a new run. With `overwrite`, a previous *run* there is removed;
    a directory holding anything a run does not write is never touched."""
    path = Path(path)
    if check_run_dir(path, overwrite):
        with exclusive_lock(path / RUN_LOCK, f"run directory {path}"):  # never under a live run
            check_run_dir(path, overwrite)  # again under the lock: nothing was added since
            for entry in path.iterdir():
                if entry.name != RUN_LOCK:
                    shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    path.mkdir(parents=True, exist_ok=True)  # `check_run_dir` probed that it can be made
    return path
