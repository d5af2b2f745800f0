"""Build a task's source and target datasets locally (`mobody data make TASK`).

What "medium" means here (also written into every dataset's metadata):

- **source** (D4RL `<robot>-medium-v2` equivalent): SAC trained online on the unchanged robot;
  the first evaluated checkpoint whose mean return (sampled actions) is within +-5 points of
  the normalized score of D4RL's medium-v2 data for that robot (halfcheetah 40.7, hopper 44.3,
  walker2d 62.1, ant 80; D4RL reference returns), else the checkpoint closest to it.
- **target** (ODRL `<task>_medium` equivalent): SAC on the shifted robot, warm-started from
  the source policy (documented shortcut; `warm_start=False` trains from scratch); the first
  checkpoint at 50 +- 10 ODRL normalized score for the task, else the closest.

Datasets are collected with sampled actions, exactly `size` transitions. Behaviour policies
are saved beside the datasets; when one exists, `make` only re-collects (minutes). Same seed,
same machine -> the same dataset (checksum).

A few behaviour policies ship with mobody (`mobody.data.policy_files`, the demo task's
medium-level pair): a build that finds no policy in the store copies the shipped one in and only
collects. They are what `mobody data make TASK --force` would train (`scripts/ship_policies.py`
rebuilds them). A policy that ends its budget outside its band keeps its training's checkpoint
beside it, and `BehaviorConfig.continue_steps` trains it on from there toward the band
(`_Build.policy`).

Which pair a training run reads (and builds when missing) is `mobody.data.pairs`'s rule.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax

from mobody import sac
from mobody.checks import Checked
from mobody.data import store
from mobody.data.behavior import BehaviorConfig, Level, sampling_policy, train_behavior
from mobody.data.collect import collect
from mobody.data.dataset import Dataset
from mobody.data.hdf5 import save_hdf5
from mobody.data.levels import behavior_metadata, confirmations, source_level, target_level
from mobody.data.policy_files import load_policy, save_policy, shipped_policy, with_file, withdrawn_policy
from mobody.data.stored import WITHDRAWN_SUFFIX, move_aside, stored_to_keep
from mobody.data.summary import data_level
from mobody.envs import get_task
from mobody.errors import MobodyError
from mobody.model_files import Checkpoint
from mobody.versions import machine, package_versions

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class MakeConfig(Checked):
    source_size: int = 1_000_000
    """Transitions in the source dataset."""
    target_size: int = 5_000
    """Transitions in the target dataset."""
    source_training: BehaviorConfig = BehaviorConfig(max_env_steps=400_000)
    """Online SAC for the source behaviour policy."""
    target_training: BehaviorConfig = BehaviorConfig(max_env_steps=200_000)
    """Online SAC for the target behaviour policy."""
    warm_start: bool = True
    """Start the target policy from the source one."""
    source_band: float = 5.0
    """Accepted distance from D4RL's medium score, in normalized points."""
    target_score: float = 50.0
    """Target behaviour level: ODRL normalized score (50 = half of expert)."""
    target_band: float = 10.0
    """Accepted distance from `target_score`, in normalized points."""
    num_envs: int = 16
    """Parallel envs for collection."""


PRESETS = {
    "medium": MakeConfig(),
    # for tests and smoke runs: random behaviour (the budget ends before the first update)
    "smoke": MakeConfig(
        source_size=2_000,
        target_size=500,
        source_training=BehaviorConfig(max_env_steps=200, random_steps=1_000, chunk=200, eval_episodes=1),
        target_training=BehaviorConfig(max_env_steps=200, random_steps=1_000, chunk=200, eval_episodes=1),
        warm_start=False,
        num_envs=4,
    ),
    # the demo's data: medium-level policies (shipped for the demo task), 50k source rows
    "demo": MakeConfig(source_size=50_000, target_size=5_000),
    "quick": MakeConfig(
        source_size=50_000,
        target_size=5_000,
        # 40k SAC steps: enough for a non-random behaviour policy on every robot (20k left
        # HalfCheetah's at a normalized score of 1)
        source_training=BehaviorConfig(
            max_env_steps=40_000, random_steps=2_000, eval_every=2_000, eval_episodes=3
        ),
        target_training=BehaviorConfig(
            max_env_steps=4_000, random_steps=0, eval_every=2_000, eval_episodes=3
        ),
    ),
}


if not all(store.MADE_NAME_PATTERN.fullmatch(f"{name}-s0") for name in PRESETS):
    raise RuntimeError("store.MADE_NAME_PATTERN must reserve the name of every data-make preset")


@dataclasses.dataclass
class MadeDatasets:
    source_path: Path
    target_path: Path
    source: Dataset
    target: Dataset
    built: list[str]
    """What this call did: 'source policy', 'source data', 'target policy', 'target data'."""


Reporter = Callable[[str, int, int, str], None]
"""reporter(phase, done, total, info): progress of one phase."""


def _short_hash(identity: dict) -> str:
    return store.content_key(identity)[:8]


def _config_identity(config: MakeConfig) -> dict:
    fields = dataclasses.asdict(config)
    fields["source_training"] = config.source_training.identity()
    fields["target_training"] = config.target_training.identity()
    return fields


def dataset_name(preset: str, seed: int, config: MakeConfig) -> str:
    """The store name of the dataset pair `config` makes: `<preset>-s<seed>` for the preset's own
    config, else `<preset>-s<seed>-<hash of the config>` (a size, budget, band or warm start that
    differs from the preset's names different data; metadata `make_config` spells it out)."""
    base = PRESETS.get(preset)
    if config == base:
        return f"{preset}-s{seed}"
    return f"{preset}-s{seed}-{_short_hash(_config_identity(config))}"


def _policy_identity(config: MakeConfig, domain: str) -> dict:
    """What determines a behaviour policy: its training, its selection band, and for a
    warm-started target policy the source policy's."""
    source = {"training": config.source_training.identity(), "band": config.source_band}
    if domain == "source":
        return source
    target = {"training": config.target_training.identity(), "score": config.target_score}
    target |= {"band": config.target_band, "warm_start": config.warm_start}
    return target | ({"source": source} if config.warm_start else {})


def policy_name(preset: str, seed: int, config: MakeConfig, domain: str) -> str:
    """The store name of a behaviour policy: `<preset>-s<seed>` after the first preset whose
    policies are the same (the demo preset's are medium's: one policy, trained or shipped once),
    else `<preset>-s<seed>-<hash of its identity>`, so a policy trained on another budget is never
    reused by mistake."""
    identity = _policy_identity(config, domain)
    for name, base in PRESETS.items():
        if _policy_identity(base, domain) == identity:
            return f"{name}-s{seed}"
    return f"{preset}-s{seed}-{_short_hash(identity)}"


def has_shipped_policies(task: str, preset: str, seed: int = 0) -> bool:
    """Whether mobody ships both behaviour policies the preset's build of `task` needs."""
    build = _Build(get_task(task).name, preset, seed, PRESETS[preset], False, None)
    return all(shipped_policy(build._policy_path(domain)) is not None for domain in ("source", "target"))


def make_datasets(
    task: str,
    preset: str = "medium",
    seed: int = 0,
    config: MakeConfig | None = None,
    force: bool = False,
    reporter: Reporter | None = None,
) -> MadeDatasets:
    """Find or build the source and target datasets of a task (see module doc)."""
    spec = get_task(task)
    if config is None:
        if preset not in PRESETS:
            raise MobodyError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
        config = PRESETS[preset]
    if config.source_size < 1 or config.target_size < 1:
        raise MobodyError("dataset sizes must be at least 1")
    build = _Build(spec.name, preset, seed, config, force, reporter)
    name = dataset_name(preset, seed, config)

    # each entry is made under its lock: a second `make` of the same data waits, then loads it
    source_path = store.dataset_path(spec.name, spec.robot, "source", name)
    source_state = None
    with store.entry_lock(source_path):
        source = None if force else stored_to_keep(source_path, spec.name, "source", build.built)
        if source is None:
            source_state, behavior = build.policy("source")
            source = build.collect("source", source_state, behavior, name, source_path)

    target_path = store.dataset_path(spec.name, spec.robot, "target", name)
    with store.entry_lock(target_path):
        target = None if force else stored_to_keep(target_path, spec.name, "target", build.built)
        if target is None:
            warm = None
            if config.warm_start and not build.has_policy("target"):
                warm = source_state if source_state is not None else build.policy("source")[0]
            target_state, behavior = build.policy("target", warm_start=warm)
            target = build.collect("target", target_state, behavior, name, target_path)
    return MadeDatasets(source_path, target_path, source, target, build.built)


@dataclasses.dataclass
class _Build:
    """One `make_datasets` call: finds or trains behaviour policies, collects and saves data."""

    task: str
    preset: str
    seed: int
    config: MakeConfig
    force: bool
    reporter: Reporter | None
    built: list[str] = dataclasses.field(default_factory=list)

    def _seed(self, domain: str) -> int:
        return self.seed if domain == "source" else self.seed + 1

    def _training(self, domain: str) -> BehaviorConfig:
        return self.config.source_training if domain == "source" else self.config.target_training

    def _report(self, phase: str):
        if self.reporter is None:
            return None
        return lambda done, total, info="": self.reporter(phase, done, total, info)

    def _policy_path(self, domain: str, config: MakeConfig | None = None) -> Path:
        spec = get_task(self.task)
        name = policy_name(self.preset, self.seed, config or self.config, domain)
        return store.policy_path(spec.name, spec.robot, domain, name)

    def _checkpoint(self, domain: str, policy: Path) -> Checkpoint:
        """Where the training of the policy file `policy` saves itself at each evaluation (beside
        it, `.partial`), so a killed build resumes it; `--force` starts it over."""
        return Checkpoint(Checkpoint.beside(policy), fresh=self.force, label=f"{domain} policy")

    def agent(self, domain: str) -> sac.SAC:
        spec = get_task(self.task).robot_spec
        return sac.SAC(self._training(domain).sac, spec.obs_dim, spec.act_dim)

    def has_policy(self, domain: str) -> bool:
        return self._policy_path(domain).exists() and not self.force

    def policy(self, domain: str, warm_start: sac.State | None = None) -> tuple[sac.State, dict]:
        """The behaviour policy of one domain: loaded from the store, copied from the shipped ones,
        or trained and saved (under the policy file's lock, so two builds train it once).

        With `continue_steps` > 0 it is the policy of the same training without them when that one
        is in its band. Else its training goes on for `continue_steps` more env steps toward the
        band, from the checkpoint kept beside a policy outside its band: as if its budget had been
        that much larger (one training, resumable at each evaluation). With no checkpoint left (a
        shipped policy, or one trained before mobody kept them) it goes on from the policy with a
        fresh replay buffer. The continued policy is saved under a name of its own.
        """
        path = self._policy_path(domain)
        if self._training(domain).continue_steps == 0:
            with store.entry_lock(path):
                return self._policy(domain, warm_start)
        base = dataclasses.replace(self, config=self._with_continuation(domain, 0))
        if not self.force and (path.exists() or shipped_policy(path) is not None):
            with store.entry_lock(path):  # a continued one stored or shipped: the base not needed
                state, behavior = self._policy(domain, warm_start)
            if behavior.get("in_band", True):  # a kill between its save and the removals
                self._kept_trainings(domain, base, remove=True)
            return state, behavior
        state, behavior = base.policy(domain, warm_start)
        if behavior.get("in_band", True):
            return state, behavior
        if behavior.get("return", -math.inf) > behavior.get("accepted_returns", [0, math.inf])[1]:
            log.warning(
                "%s policy: %s overshot its band (return %.1f): training on would not bring it down;"
                " it is used as it is (a smaller --%s-eval-every catches a policy inside its band)",
                domain, base._policy_path(domain).name, behavior["return"], domain,
            )  # fmt: skip
            return state, behavior
        with store.entry_lock(base._policy_path(domain)), store.entry_lock(path):
            return self._continued(domain, base, warm_start, state, behavior)

    def _with_continuation(self, domain: str, steps: int) -> MakeConfig:
        field = "source_training" if domain == "source" else "target_training"
        training = dataclasses.replace(self._training(domain), continue_steps=steps)
        return dataclasses.replace(self.config, **{field: training})

    def _kept_trainings(
        self, domain: str, base: _Build, remove: bool = False
    ) -> tuple[Checkpoint, Checkpoint]:
        """The trainings a continuation of `base`'s policy goes on from: the base's own, kept beside
        it while it is outside its band, and the one from its policy with a fresh replay buffer
        (one per base policy, whatever the continuation's length: the budget is not part of what a
        checkpoint must match); removed once a continued policy is in its band."""
        policy = base._policy_path(domain)
        own = Checkpoint(Checkpoint.beside(policy), label=f"{domain} policy")
        fresh = Checkpoint(
            policy.with_name(policy.name + ".fresh.partial"), fresh=self.force, label=f"{domain} policy"
        )
        if remove:
            own.remove()
            fresh.remove()
        return own, fresh

    def _continued(self, domain, base: _Build, warm_start, state, behavior) -> tuple[sac.State, dict]:
        """The continuation of `base`'s policy (`state`, `behavior`, outside its band): see `policy`."""
        spec = get_task(self.task)
        training, path = self._training(domain), self._policy_path(domain)
        # the base's training, just trained or found: never started over here (--force did that)
        own, fresh = self._kept_trainings(domain, base)
        extend = own.path.exists()
        level = self._level(domain)
        progress = self._report(f"{domain} policy (continued)")
        if extend:  # the same training, on a larger budget
            budget = training.max_env_steps + training.continue_steps
            seed, start, checkpoint = self._seed(domain), warm_start, own
        else:  # from the policy, a fresh replay buffer and noise of its own
            budget = training.continue_steps
            seed, start, checkpoint = self._seed(domain) + 1, state, fresh
        result = train_behavior(
            spec.name,
            domain,
            level,
            dataclasses.replace(training, max_env_steps=budget, continue_steps=0),
            seed,
            warm_start=start,
            progress=None if progress is None else _training_progress(progress, budget),
            checkpoint=checkpoint,
            resume_only=extend,
        )
        # env steps count from the base training's start: the extended training's do already
        base_steps = behavior.get("trained_env_steps", 0)
        before = 0 if extend else base_steps
        warm = behavior.get("warm_started_from_source", False)
        continued = behavior_metadata(result, level, spec.name, domain, warm)
        continued |= {
            "continued_from": base._policy_path(domain).name,
            "continued_env_steps": before + result.env_steps - base_steps,
            "continued_with": "the training's checkpoint" if extend else "a fresh replay buffer",
            "trained_env_steps": before + result.env_steps,
            "training_seconds": (0.0 if extend else behavior.get("training_seconds", 0.0)) + result.seconds,
            "checkpoint_env_steps": before + result.chosen.env_steps,
            "evaluations": [[before + e.env_steps, e.mean_return] for e in result.evaluations],
            "confirmations": confirmations(result.evaluations, before),
        }
        written = save_policy(result.state, continued, path)
        if result.in_band:  # else the trainings stay, for a longer continuation to go on from
            self._kept_trainings(domain, base, remove=True)
        n = continued["continued_env_steps"]
        self.built.append(f"{domain} policy (continued, {n} more env steps)")
        return result.state, with_file(continued, path, written)

    def _level(self, domain: str) -> Level:
        spec = get_task(self.task)
        if domain == "source":
            return source_level(spec.robot, self.config)
        return target_level(spec.name, self.config)

    def _policy(self, domain: str, warm_start: sac.State | None) -> tuple[sac.State, dict]:
        spec = get_task(self.task)
        training = self._training(domain)
        agent = self.agent(domain)
        path = self._policy_path(domain)
        if self.has_policy(domain) and (why := withdrawn_policy(path)) is not None:
            aside = move_aside(path, WITHDRAWN_SUFFIX)  # (under the policy's lock) kept, not used
            log.warning("%s policy %s is %s: moved to %s", domain, path.name, why, aside.name)
            self.built.append(f"{domain} policy replaced (withdrawn: {aside.name})")
        if self.has_policy(domain):
            state, behavior = load_policy(agent, path)
            if behavior.get("in_band", True):  # a kill between the save and the removal
                self._checkpoint(domain, path).remove()
            return state, behavior
        shipped = None if self.force else shipped_policy(path)
        if shipped is not None:
            with store.atomic_path(path) as tmp:
                tmp.write_bytes(shipped.read_bytes())
            self._checkpoint(domain, path).remove()  # a training of it cut off before: not needed now
            self.built.append(f"{domain} policy (copied from the shipped one)")
            return load_policy(agent, path)
        level = self._level(domain)
        progress = self._report(f"{domain} policy")
        result = train_behavior(
            spec.name,
            domain,
            level,
            training,
            self._seed(domain),
            warm_start=warm_start,
            progress=None if progress is None else _training_progress(progress, training.max_env_steps),
            checkpoint=self._checkpoint(domain, path),
        )
        behavior = behavior_metadata(result, level, spec.name, domain, warm_start is not None)
        written = save_policy(result.state, behavior, path)
        if result.in_band:  # else it stays, for a continuation to go on from (`policy`)
            self._checkpoint(domain, path).remove()
        self.built.append(f"{domain} policy")
        return result.state, with_file(behavior, path, written)

    def collect(self, domain: str, state: sac.State, behavior: dict, name: str, path: Path) -> Dataset:
        size = self.config.source_size if domain == "source" else self.config.target_size
        dataset = _collect(
            self.task,
            domain,
            state,
            self._training(domain),
            size,
            self.config.num_envs,
            self._seed(domain),
            behavior,
            self._report(f"{domain} data"),
        )
        dataset.metadata["dataset_name"] = name
        dataset.metadata["make"] = {"preset": self.preset, "config": dataclasses.asdict(self.config)}
        dataset.metadata["data_level"] = data_level(dataset)  # its own rows' level (`data list`)
        save_hdf5(dataset, path)
        self.built.append(f"{domain} data")
        return dataset


def _training_progress(progress, total):
    best = {"return": None}

    def on_step(steps: int, evaluation, metrics):
        if evaluation is not None:
            best["return"] = evaluation.mean_return
        info = "" if best["return"] is None else f"eval return {best['return']:.0f}"
        progress(steps, total, info)

    return on_step


def _collect(task, domain, state, training, size, num_envs, seed, behavior, progress) -> Dataset:
    agent = sac.SAC(training.sac, get_task(task).robot_spec.obs_dim, get_task(task).robot_spec.act_dim)
    policy = sampling_policy(agent, state.actor_params, jax.random.PRNGKey(seed + 7))
    start = time.perf_counter()
    dataset = collect(
        task,
        domain,
        policy,
        size,
        num_envs=min(num_envs, size),
        seed=seed + 20_000,
        progress=None if progress is None else (lambda done: progress(done, size)),
    )
    dataset.metadata.update(
        {
            "origin": "made",
            "robot": get_task(task).robot,
            "behavior": dict(behavior),
            "collection_seconds": time.perf_counter() - start,
            "seed": seed,
            "versions": package_versions(),
            "machine": machine(),
        }
    )
    return dataset
