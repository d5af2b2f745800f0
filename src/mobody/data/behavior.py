"""Train a behaviour policy online with SAC until it reaches a target level ("medium").

The loop alternates host and device: `chunk` env steps with the current policy (host, one
jitted action call per step), then `chunk` SAC updates in one jitted `lax.scan` that samples
its batches from a device-resident replay buffer. Every `eval_every` steps the policy is
evaluated with *sampled* actions (the way it will collect data); an evaluation that reaches
the band (or passes it) is confirmed on `confirm_episodes` more episodes, whose mean is then
the evaluation's (so a lucky few episodes of a noisy policy do not stop the training: the
winner's curse of many small evaluations); the evaluated state closest to the target so far
is kept, and training stops at the first evaluation inside the target band, or when one
overshoots it, or at the step budget. The chosen checkpoint is the evaluated
one closest to the target (the first inside the band when there is one). With a `Checkpoint`,
each evaluation saves the training and a cut-off one resumes exactly (`train_behavior`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mobody import sac
from mobody.checks import Checked
from mobody.envs import get_task, make
from mobody.errors import MobodyError
from mobody.evaluate import VectorRollout
from mobody.model_files import Checkpoint

log = logging.getLogger(__name__)


CONFIRM_SEEDS = 10_000_000
"""Added to a confirmation's env seeds, away from every evaluation's own."""

_BUDGET_FIELDS = ("max_env_steps", "continue_steps", "continue_segment")
"""What `BehaviorConfig.training_identity` leaves out: a checkpoint of a smaller budget is the same
training (`continue_segment` is a field identities saved before d18fa91 kept)."""


@dataclasses.dataclass(frozen=True)
class BehaviorConfig(Checked):
    max_env_steps: int = 300_000
    """Step budget of online training."""
    random_steps: int = 5_000
    """Uniform-random actions before the first update (skipped when warm-starting)."""
    chunk: int = 1_000
    """Env steps collected, then updates done, per dispatch."""
    eval_every: int = 5_000
    """Evaluate the policy every this many env steps."""
    eval_episodes: int = 5
    """Episodes per evaluation (sampled actions, run in parallel)."""
    confirm_episodes: int = 100
    """Episodes of the confirmation an evaluation that reaches the band gets (its mean replaces
    the evaluation's); 0: none, as mobody before 2026-12-22 chose its policies."""
    batch_size: int = 256
    """SAC mini-batch."""
    sac: sac.Config = dataclasses.field(default_factory=sac.Config)
    """SAC hyperparameters."""
    continue_steps: int = 0
    """Further env steps for a policy that ended its budget outside its band
    (`mobody data make --source-continue-steps`): its training goes on, from the checkpoint kept
    beside a policy outside its band, as if its budget had been this much larger (from its policy
    with a fresh replay buffer when no checkpoint is left)."""

    def identity(self) -> dict:
        """What determines the policy this trains: every field, the continuation only when asked
        for and the confirmation only when it is not the default's (so names of policies trained
        before they existed do not change: the shipped ones were checked against 50 new
        episodes, docs/datasets.md "A lucky evaluation")."""
        fields = dataclasses.asdict(self)
        if self.continue_steps == 0:
            del fields["continue_steps"]
        if self.confirm_episodes == BehaviorConfig.confirm_episodes:
            del fields["confirm_episodes"]
        return fields

    def training_identity(self) -> dict:
        """What determines the training up to any env step: every field but the budget's, so that
        a longer budget goes on from a shorter one's checkpoint and ends where one training of the
        longer budget ends (with budgets that are multiples of `eval_every`)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in _BUDGET_FIELDS}


@dataclasses.dataclass(frozen=True)
class Level:
    """Where to stop: a target return and the band around it that counts as reached."""

    target_return: float
    low: float
    high: float
    definition: str


@dataclasses.dataclass
class Evaluation:
    env_steps: int
    mean_return: float
    """The mean of `returns`: of the confirmation's episodes when there was one."""
    returns: list[float]
    screened: float | None = None
    """With a confirmation: the mean of the `eval_episodes` that called for it."""


@dataclasses.dataclass
class BehaviorResult:
    sac: sac.SAC
    state: sac.State
    """Training state at the chosen checkpoint (actor params are what collects data)."""
    evaluations: list[Evaluation]
    chosen: Evaluation
    in_band: bool
    env_steps: int
    seconds: float


@functools.partial(jax.jit, donate_argnums=0)
def _insert(buffer: dict, rows: dict, position: jax.Array) -> dict:
    return {k: jax.lax.dynamic_update_slice_in_dim(buffer[k], rows[k], position, axis=0) for k in buffer}


def train_behavior(
    task: str,
    domain: str,
    level: Level,
    config: BehaviorConfig,
    seed: int,
    warm_start: sac.State | None = None,
    progress: Callable[[int, Evaluation | None, dict], None] | None = None,
    checkpoint: Checkpoint | None = None,
    resume_only: bool = False,
    **env_kwargs,
) -> BehaviorResult:
    """Online SAC in one domain of a task until `level` is reached (see module doc).

    With `checkpoint`, every evaluation saves the whole training there (SAC state, the evaluated
    state closest to the target so far, the replay buffer, keys, the numpy generator, the
    evaluations and where the env's episode began), and a call with the same arguments resumes
    from it: it replays the current episode's actions from its reset to put the env back
    exactly, so the result is the one an uninterrupted training gives. The budget is not part of
    what must match: a call with a larger `max_env_steps` goes on from the checkpoint of a smaller
    one, and ends where one training of the larger budget ends (`BehaviorConfig.training_identity`);
    one saved past this call's budget is refused (MobodyError), never trained over. With
    `resume_only`, a checkpoint that cannot be resumed is a MobodyError too (never started over)."""
    start = time.perf_counter()
    env = make(task, domain, **env_kwargs)
    episode_limit = get_task(task).robot_spec.episode_steps
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = sac.SAC(config.sac, obs_dim, act_dim)
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    state = warm_start if warm_start is not None else agent.init(init_key)
    random_steps = 0 if warm_start is not None else config.random_steps
    evaluator = VectorRollout(task, domain, config.eval_episodes, **env_kwargs)
    rng = np.random.default_rng(seed)

    capacity = max(config.max_env_steps, 1)
    buffer = {
        "observations": jnp.zeros((capacity, obs_dim), jnp.float32),
        "actions": jnp.zeros((capacity, act_dim), jnp.float32),
        "rewards": jnp.zeros((capacity,), jnp.float32),
        "next_observations": jnp.zeros((capacity, obs_dim), jnp.float32),
        "terminals": jnp.zeros((capacity,), jnp.float32),
    }
    update_chunk = sac.replay_update_chunk(agent, config.batch_size, config.chunk)

    def evaluate(step: int) -> Evaluation:
        nonlocal key
        key, eval_key = jax.random.split(key)
        policy = sampling_policy(agent, state.actor_params, eval_key)
        returns = evaluator.returns(policy, seed=seed + 10_000 + step)
        screened = float(np.mean(returns))
        if not (config.confirm_episodes and screened >= level.low):
            return Evaluation(step, screened, [float(r) for r in returns])
        more = evaluator.returns(policy, seed=seed + CONFIRM_SEEDS + step, episodes=config.confirm_episodes)
        return Evaluation(step, float(np.mean(more)), [float(r) for r in more], screened)

    evaluations: list[Evaluation] = []
    closest: _Closest = _Closest(level)
    episode = _Episode(env, seed)
    steps, metrics, seconds_before = 0, {}, 0.0
    identity = _identity(task, domain, level, config, seed, warm_start, env_kwargs)
    resumed = None
    if checkpoint is not None:
        resumed = _resume(checkpoint, identity, config.max_env_steps, state, buffer, episode, level, rng)
        if resumed is None and resume_only:
            raise MobodyError(
                f"{checkpoint.label}: {checkpoint.path} could not be resumed (see the warning above):"
                " delete it to go on from the policy with a fresh replay buffer, or --force to start over"
            )
    if resumed is not None:
        state, closest, buffer, key, steps, evaluations, obs, seconds_before = resumed
    else:
        if warm_start is not None:
            evaluations.append(evaluate(0))
            closest.offer(0, evaluations[0], state)
        obs = episode.reset()
    while not _should_stop(evaluations, level) and steps < config.max_env_steps:
        n = min(config.chunk, config.max_env_steps - steps)
        rows = {k: np.zeros((n,) + v.shape[1:], np.float32) for k, v in buffer.items()}
        key, act_key = jax.random.split(key)
        for i in range(n):
            if steps + i < random_steps:
                action = rng.uniform(-1.0, 1.0, act_dim)
            else:
                action = np.asarray(act_at(agent, state.actor_params, obs[None], act_key, i))[0]
            next_obs, reward, terminated, truncated, _ = episode.step(action)
            rows["observations"][i], rows["actions"][i], rows["rewards"][i] = obs, action, reward
            rows["next_observations"][i], rows["terminals"][i] = next_obs, float(terminated)
            obs = next_obs
            if terminated or truncated or episode.steps >= episode_limit:
                obs = episode.reset(row=steps + i + 1)
        buffer = _insert(buffer, {k: jnp.asarray(v) for k, v in rows.items()}, steps)
        steps += n
        if steps >= random_steps:
            key, update_key = jax.random.split(key)
            state, metrics = update_chunk(state, buffer, steps, update_key)
            metrics = {k: float(v) for k, v in metrics.items()}
        evaluation = None
        if steps % config.eval_every == 0 or steps >= config.max_env_steps:
            evaluation = evaluate(steps)
            evaluations.append(evaluation)
            closest.offer(len(evaluations) - 1, evaluation, state)
            if checkpoint is not None:
                seconds = time.perf_counter() - start + seconds_before
                saved = (
                    identity,
                    state,
                    closest,
                    buffer,
                    key,
                    rng,
                    steps,
                    evaluations,
                    episode,
                    obs,
                    seconds,
                )
                _save(checkpoint, *saved)
        if progress is not None:
            progress(steps, evaluation, metrics)
    env.close()
    evaluator.close()
    if not evaluations:  # a budget smaller than one chunk and no evaluation yet
        evaluations.append(evaluate(steps))
        closest.offer(0, evaluations[0], state)
    index, in_band = _choose(evaluations, level)
    if index != closest.index:
        raise RuntimeError(f"behaviour policy: kept evaluation {closest.index}, chose {index}")
    return BehaviorResult(
        sac=agent,
        state=closest.state,
        evaluations=evaluations,
        chosen=evaluations[index],
        in_band=in_band,
        env_steps=steps,
        seconds=time.perf_counter() - start + seconds_before,
    )


class _Closest:
    """The evaluated training state `_choose` picks, kept as the evaluations come: the first one
    inside the band, once there is one; before, the one closest to the target return (the
    earliest of equals; a non-finite return is never closer)."""

    def __init__(
        self, level: Level, index: int = -1, distance: float = np.inf, state=None, in_band: bool = False
    ) -> None:
        self.level, self.index, self.distance, self.state, self.in_band = (
            level,
            index,
            distance,
            state,
            in_band,
        )

    def offer(self, index: int, evaluation: Evaluation, state) -> None:
        if self.in_band:
            return
        in_band = self.level.low <= evaluation.mean_return <= self.level.high
        distance = _distance(evaluation, self.level)
        if in_band or distance < self.distance or self.index < 0:
            self.index, self.distance, self.state, self.in_band = index, distance, state, in_band


class _Episode:
    """The training env and where its current episode began: the buffer row of its first step,
    the env's generator before its reset (None: the first reset, seeded) and the actions stepped
    since, as given (float64 random actions would not replay from their float32 buffer copies),
    which is all a resumed training needs to put the env back by replaying them."""

    def __init__(self, env, seed: int) -> None:
        self.env, self.seed = env, seed
        self.start_row, self.reset_rng, self.actions = 0, None, []

    @property
    def steps(self) -> int:
        return len(self.actions)

    def reset(self, row: int | None = None, rng_state: dict | None = None) -> np.ndarray:
        if row is None:  # the first episode of the training
            self.start_row, self.reset_rng = 0, None
            obs, _ = self.env.reset(seed=self.seed)
        else:
            generator = self.env.unwrapped.np_random.bit_generator
            if rng_state is not None:
                generator.state = rng_state
            self.start_row, self.reset_rng = row, generator.state
            obs, _ = self.env.reset()
        self.actions = []
        return obs

    def step(self, action):
        self.actions.append(np.array(action, np.float64))
        return self.env.step(action)


def _identity(task, domain, level, config, seed, warm_start, env_kwargs) -> dict:
    """What a checkpoint must have been saved by to be resumed: the call's arguments (a digest of
    the warm-start state's arrays)."""
    warm = None
    if warm_start is not None:
        digest = hashlib.sha256()
        for leaf in jax.tree.leaves(warm_start):
            digest.update(np.asarray(leaf).tobytes())
        warm = digest.hexdigest()
    return json.loads(json.dumps({
        "task": task, "domain": domain, "level": dataclasses.asdict(level),
        "config": config.training_identity(), "seed": seed, "warm_start": warm,
        "env_kwargs": {k: repr(v) for k, v in sorted(env_kwargs.items())},
    }))  # fmt: skip


def _without_budget(identity: dict) -> dict:
    config = {k: v for k, v in identity.get("config", {}).items() if k not in _BUDGET_FIELDS}
    return identity | {"config": config}


def _save(checkpoint, identity, state, closest, buffer, key, rng, steps, evaluations, episode, obs, seconds):
    arrays = {
        "state": state,
        "closest": closest.state,
        "buffer": {k: np.asarray(v[:steps]) for k, v in buffer.items()},
        "key": key,
    }
    info = {
        "identity": identity,
        "steps": steps,
        "closest": [closest.index, closest.distance, closest.in_band],
        "evaluations": [dataclasses.asdict(e) for e in evaluations],
        "rng": rng.bit_generator.state,
        # as stepped, in JSON: exact float64 (the arrays would come back as float32)
        "episode": {
            "start_row": episode.start_row,
            "reset_rng": episode.reset_rng,
            "actions": [action.tolist() for action in episode.actions],
        },
        "obs": np.asarray(obs, np.float64).tolist(),
        "seconds": seconds,
    }
    try:
        checkpoint.save(arrays, info)
    except OSError as error:  # a full disk costs the resumability, not the training
        log.warning(
            "%s: could not save %s (%s); training on without it", checkpoint.label, checkpoint.path, error
        )


def _resume(
    checkpoint, identity: dict, budget: int, state, buffer, episode: _Episode, level: Level,
    rng: np.random.Generator,
):  # fmt: skip
    """(state, closest, buffer, key, steps, evaluations, obs, seconds so far) of the training
    saved in `checkpoint`, with the env put back where it was and `rng` where it was; None (the
    training starts over, with a warning) when there is none or it was saved by another call."""
    saved = checkpoint.read()
    if saved is None:
        return None
    info, raw = saved

    def refuse(why: str) -> None:
        log.warning("%s: not resuming from %s (%s); starting over", checkpoint.label, checkpoint.path, why)

    # a checkpoint of mobody before 9bcafc5 keeps no identity (its file name, a hash of the build,
    # is it) and no episode actions (the buffer's are those stepped after the random phase)
    legacy = "identity" not in info
    saved_identity = None if legacy else _without_budget(info["identity"])
    if saved_identity is not None and "confirm_episodes" not in saved_identity["config"]:
        # saved before confirmations existed: the same training under any confirmation if none of
        # its evaluations reached the band (none would have been confirmed). One that did (its
        # last, which stopped it: a kill before its policy was saved, or an overshoot kept for a
        # continuation) was not confirmed, and this training would confirm it: not the same
        reached = any(e.get("mean_return", -math.inf) >= level.low for e in info.get("evaluations", ()))
        if reached:
            return refuse("saved before confirmations, with an evaluation that reached the band unconfirmed")
        saved_identity["config"] = saved_identity["config"] | {
            "confirm_episodes": identity["config"]["confirm_episodes"]
        }
    if saved_identity is not None and saved_identity != identity:
        return refuse("saved by a training with other arguments")
    steps, saved_episode = int(info["steps"]), info["episode"]
    if steps > budget:  # a longer training went on in it: not to be trained over
        raise MobodyError(
            f"{checkpoint.label}: {checkpoint.path} holds this training at env step {steps}, past this"
            f" budget of {budget} env steps: ask for a budget of at least {steps} (a longer"
            " --*-continue-steps), or --force to start over"
        )
    template = {
        "state": state,
        "closest": state,
        "buffer": {k: np.zeros((steps,) + v.shape[1:], np.float32) for k, v in buffer.items()},
        "key": jax.random.PRNGKey(0),
    }
    restored = checkpoint.restore(template, raw)
    if restored is None:
        return None
    if saved_episode["reset_rng"] is None:
        obs = episode.reset()
    else:
        obs = episode.reset(row=int(saved_episode["start_row"]), rng_state=saved_episode["reset_rng"])
    actions = saved_episode.get("actions")
    if legacy:
        log.warning("%s: %s is of an older format; resuming on its file name's word", checkpoint.label,
                    checkpoint.path)  # fmt: skip
        actions = np.asarray(restored["buffer"]["actions"][int(saved_episode["start_row"]) : steps])
    for action in actions:
        obs = episode.step(np.asarray(action, np.float64))[0]
    if not np.array_equal(np.asarray(obs, np.float64), np.asarray(info["obs"], np.float64)):
        return refuse("the env does not replay to where it was left")
    saved_rows = restored["buffer"]
    full = {k: jax.lax.dynamic_update_slice_in_dim(v, saved_rows[k], 0, axis=0) for k, v in buffer.items()}
    evaluations = [Evaluation(**e) for e in info["evaluations"]]
    index = int(info["closest"][0])  # its distance and band follow from its evaluation
    chosen = evaluations[index]
    in_band = level.low <= chosen.mean_return <= level.high
    closest = _Closest(level, index, _distance(chosen, level), restored["closest"], in_band)
    rng.bit_generator.state = info["rng"]
    log.info("%s: resuming from %s at env step %d", checkpoint.label, checkpoint.path, steps)
    seconds = float(info.get("seconds", 0.0))
    return restored["state"], closest, full, restored["key"], steps, evaluations, obs, seconds


@functools.partial(jax.jit, static_argnums=0)
def act_at(agent: sac.SAC, actor_params, observations, key: jax.Array, counter):
    """Sampled actions with the noise of call number `counter` (one dispatch per call)."""
    return agent.act(actor_params, observations, jax.random.fold_in(key, counter))


def sampling_policy(agent: sac.SAC, actor_params, key: jax.Array):
    """A host policy `obs[n, d] -> actions[n, a]` drawing fresh noise on every call."""
    calls = iter(range(2**31 - 1))

    def policy(observations: np.ndarray) -> np.ndarray:
        obs = jnp.asarray(observations, jnp.float32)
        return np.asarray(act_at(agent, actor_params, obs, key, next(calls)))

    return policy


def _should_stop(evaluations: list[Evaluation], level: Level) -> bool:
    return bool(evaluations) and evaluations[-1].mean_return >= level.low


def _distance(evaluation: Evaluation, level: Level) -> float:
    """How far an evaluation is from the target return; infinite for a non-finite return (a
    diverged training), so that it is never the closest."""
    distance = abs(evaluation.mean_return - level.target_return)
    return distance if np.isfinite(distance) else np.inf


def _choose(evaluations: list[Evaluation], level: Level) -> tuple[int, bool]:
    for i, e in enumerate(evaluations):
        if level.low <= e.mean_return <= level.high:
            return i, True
    return int(np.argmin([_distance(e, level) for e in evaluations])), False
