"""The shape of every algorithm: the hooks an algorithm module defines, stated once.

An algorithm is one module of `mobody.algos` (td3bc.py is the model to copy) registered in
`mobody.algos.registry.ALGORITHMS`. The engine (`mobody.train`) owns sampling, scanning, evaluation,
logging, checkpoints and pretrained artifacts; the module owns the objective, as pure functions
of its frozen `Config`, the run's `Spec` and its `State` (a pytree of arrays).

Seven hooks are required (`NAME`, `Config`, `State`, `draws`, `init`, `update`, `act`); the
others are optional, and `from_module` fills in the defaults below for the ones a module leaves
out, so the engine, the CLI, the grid runner and the benchmarks call every hook the same way.
`tests/test_protocol.py` holds every registered module to this protocol.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping
from types import ModuleType
from typing import Any, Protocol, runtime_checkable

import jax

from mobody.algos.base import Batch, Spec
from mobody.artifacts import Artifact

Draw = tuple[str, int] | tuple[str, int, int]
"""(buffer name, rows): `rows` uniformly drawn rows of the buffer; or (buffer name, rows, length):
`rows` windows of `length` consecutive rows from uniformly drawn starts, cut at the end of the
start's episode (the buffer holds `episode_last`; each field gets a (rows, length) leading shape
and the batch a `mask`, 0 on the padding: `mobody.chunks.windows_at`, REAG's Decision
Transformer)."""

Draws = dict[str, Draw]
"""batch name -> its `Draw`: `{"source": ("source", 128)}` puts 128 rows of the source buffer in
`batch["source"]` at every step (`mobody.chunks.make_step` samples them)."""

SEED_SUFFIX = "_seed"
"""A config field named `*_seed` is the seed of a pretrained artifact (MOBODY's and MOPO's
`dynamics_seed`, BOSA's `cvae_seed`, REAG's `returns_seed`) and nothing else: the grid runner sets
every one to the cell's run seed (`mobody.bench.runner.model_seeded`), and runs whose configs
differ only in these fields train as one seed group (`mobody.train.group`). A seed `update` or
`setup` reads comes from the key the engine passes, never from a config field."""

BATCH_FIELDS = ("source_batch", "target_batch")
"""The field names of the rows per step of each domain in the ODRL batch: `mobody.algos.base.
real_draws(config)` reads them (an algorithm that draws real rows otherwise names its own
fields); `model_batch`, where a config has it, is the model rows per step its `update` adds
(`mobody.bench.speed` counts them in the rows per step)."""


@runtime_checkable
class Algorithm(Protocol):
    """Every hook of an algorithm module (written as methods; a module defines them as functions).

    What the engine relies on besides the hooks, by name:

    - `Config`'s values are checked by their field names' endings (`mobody.checks`): `*seed` a seed
      in [0, 1e9]; integers at least 1 unless named `*seed` or ending in one of
      `checks.ZERO_ALLOWED_INTS` (may be 0: off); floats finite, `discount`/`tau` in (0, 1],
      `expectile` in (0, 1), `lr`/`*_lr`/`*temperature` positive, `*ratio`/`*fraction` in [0, 1],
      endings in `checks.NON_NEGATIVE_FLOATS` not negative; tuples non-empty, every int in them
      at least 1 and every float finite and not negative (None, bools, literals and nested
      configs pass; a nested config checks itself). A field's name states its range: name it so
      the rule fits, and refuse the rest in `__post_init__`;
    - `*_seed` fields are pretrained artifacts' seeds only (`SEED_SUFFIX`);
    - `source_batch` / `target_batch` are the real rows per step (`BATCH_FIELDS`);
    - `draws` returns `Draws`: rows, or windows of a buffer that holds `episode_last`.
    """

    NAME: str
    """The registry name: `mobody train --algo NAME`, the CLI's `--NAME.*` options, grid cells."""

    Config: type
    """A frozen dataclass of the algorithm's settings inheriting `mobody.checks.Checked` (every
    value range-checked on construction); each field has a one-line docstring (it becomes
    `--help`); its own `__post_init__` (calling `super()` first) refuses what the rules cannot."""

    State: type
    """A `flax.struct.PyTreeNode` of arrays only (params, optimiser states, step, owned buffers),
    so a checkpoint restores it as is."""

    # --- required ---

    def draws(self, config) -> Draws:
        """What the engine samples for each step, from the buffers `setup` returns: rows, or
        windows of consecutive rows (`Draw`)."""
        ...

    def init(self, config, spec: Spec, key: jax.Array):
        """The initial `State`."""
        ...

    def update(self, config, spec: Spec, state, batch: dict[str, Batch], key: jax.Array) -> tuple[Any, dict]:
        """One gradient step: (new state, scalar metrics). Pure and jittable; the engine scans it."""
        ...

    def act(self, config, spec: Spec, state, observations: jax.Array) -> jax.Array:
        """Deterministic actions for evaluation in the target domain (jitted by the engine)."""
        ...

    # --- optional: from_module supplies the defaults below ---

    def artifacts(self, config) -> dict[str, Artifact]:
        """Pretrained models the algorithm needs, by name (default: none). The engine loads or
        trains and caches each once (`mobody.artifacts.obtain`) and hands `artifact.model(...)`
        to `setup` and `periodic` as `models[name]`."""
        ...

    def setup(self, config, spec: Spec, buffers: dict, models: dict, key: jax.Array) -> dict:
        """Once before training: the device buffers the run samples (default: unchanged), e.g.
        source rewards relabelled, or a pooled buffer. Deterministic in `key`."""
        ...

    def attach(self, config, spec: Spec, state, models: dict):
        """Once after `init` or a checkpoint restore: the state holding the pretrained models its
        `update` reads at every step (default: unchanged), e.g. BOSA's frozen CVAEs."""
        ...

    def period(self, config) -> int | None:
        """Steps between calls of `periodic` (default None: never)."""
        ...

    def periodic(self, config, spec: Spec, state, buffers: dict, models: dict, key: jax.Array):
        """Inside the compiled chunk, before every step whose index is a multiple of `period`:
        the new state (e.g. model rollouts into the state's model buffer)."""
        ...

    def step_count(self, state) -> jax.Array:
        """Updates done so far, as an int array (default `state.step`); schedules `periodic` when
        the period does not divide the chunk."""
        ...

    def episode_start(self, config, spec: Spec, state, observations: jax.Array):
        """The evaluation context of a round of episodes from their first observations (default:
        none). With `act_in_episode`, for a policy that conditions on more than the current
        observation (REAG's Decision Transformer: a return target and the last steps)."""
        ...

    def act_in_episode(
        self, config, spec: Spec, state, context, observations: jax.Array, rewards: jax.Array
    ) -> tuple[Any, jax.Array]:
        """(new context, deterministic actions) for one evaluation step, given the rewards of the
        step before (zeros at the first); jitted by the engine, the context stays on the device
        (default: the context unchanged and `act`'s actions)."""
        ...

    def for_task(self, config, task: str):
        """The config with its task-dependent defaults filled in (REAG: the episode length);
        called once when a run starts, so config.json and every cache key hold the resolved
        values; must leave a resolved config unchanged (default: the config as is)."""
        ...

    def smoke(self, config):
        """A tiny config of the same algorithm for tests and smoke runs (default: every
        `*hidden_dims` field, nested configs included, set to 32 x 32)."""
        ...


REQUIRED = ("NAME", "Config", "State", "draws", "init", "update", "act")
OPTIONAL = (
    "artifacts", "setup", "attach", "period", "periodic", "step_count", "episode_start", "act_in_episode",
    "for_task", "smoke",
)  # fmt: skip


def shrink_hidden_dims(config):
    """Every field ending in `hidden_dims` set to (32, 32), nested configs included."""
    changes = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if field.name.endswith("hidden_dims"):
            changes[field.name] = (32, 32)
        elif dataclasses.is_dataclass(value):
            changes[field.name] = shrink_hidden_dims(value)
    return dataclasses.replace(config, **changes)


def _no_artifacts(config) -> dict:
    return {}


def _unchanged_buffers(config, spec, buffers, models, key):
    return buffers


def _unchanged_attach(config, spec, state, models):
    return state


def _no_period(config):
    return None


def _unchanged_state(config, spec, state, buffers, models, key):
    return state


def _state_step(state):
    return state.step


def _no_context(config, spec, state, observations):
    return ()


def _config_as_is(config, task):
    return config


DEFAULTS = {
    "artifacts": _no_artifacts,
    "setup": _unchanged_buffers,
    "attach": _unchanged_attach,
    "period": _no_period,
    "periodic": _unchanged_state,
    "step_count": _state_step,
    "episode_start": _no_context,
    "for_task": _config_as_is,
    "smoke": shrink_hidden_dims,
}


def _act_without_context(module):
    def act_in_episode(config, spec, state, context, observations, rewards):
        return context, module.act(config, spec, state, observations)

    return act_in_episode


MODULE_DEFAULTS = {"act_in_episode": _act_without_context}
"""Defaults made from the module's own hooks (`act_in_episode`: `act`, the context unchanged)."""


def hook_parameters(function) -> list[str]:
    """Parameter names of a hook (without `self` for the protocol's methods)."""
    return [name for name in inspect.signature(function).parameters if name != "self"]


class AlgorithmModule:
    """An algorithm module with every hook of `Algorithm`: its own, or the default."""

    def __init__(self, module: ModuleType | type, required: tuple[str, ...] = REQUIRED):
        missing = [hook for hook in required if not hasattr(module, hook)]
        if missing:
            raise TypeError(f"{getattr(module, '__name__', module)} lacks the required hooks {missing}")
        self.module = module
        for hook in REQUIRED + OPTIONAL:
            if hasattr(module, hook) or hook in DEFAULTS:
                setattr(self, hook, getattr(module, hook, DEFAULTS.get(hook)))
        for hook, default in MODULE_DEFAULTS.items():
            if not hasattr(module, hook):
                setattr(self, hook, default(module))

    def __repr__(self) -> str:
        return (
            f"<algorithm {getattr(self, 'NAME', '?')} from {getattr(self.module, '__name__', self.module)}>"
        )


def from_module(
    module: ModuleType | type | AlgorithmModule, required: tuple[str, ...] = REQUIRED
) -> AlgorithmModule:
    """The algorithm a module defines (an `AlgorithmModule` is returned as is). `required`: the
    hooks the caller needs (the compiled step needs only `draws` and `update`)."""
    return module if isinstance(module, AlgorithmModule) else AlgorithmModule(module, required)


def untrained_models(algo: ModuleType | AlgorithmModule, config, spec: Spec, key: jax.Array) -> dict:
    """{name: model} with untrained parameters for every declared artifact (speed benchmarks and
    tests: a step costs the same whatever the model has learned)."""
    declared: Mapping[str, Artifact] = from_module(algo).artifacts(config)
    keys = [key] if len(declared) == 1 else list(jax.random.split(key, max(len(declared), 1)))
    return {
        name: artifact.untrained(spec.obs_dim, spec.act_dim, k)
        for (name, artifact), k in zip(declared.items(), keys, strict=False)
    }
