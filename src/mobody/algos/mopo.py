"""MOPO (Yu et al., NeurIPS 2020) on combined source + target data: the paper's model-based baseline.

The MOBODY paper "learns the dynamics with the combined offline source and target data" and
follows OfflineRL-Kit (spec `baselines.md` §4); this is the comparison that motivates MOBODY (its
Figure 1: dynamics learned from D_src ∪ D_trg resemble the source).

- **setup** (once, deterministic in `dynamics_seed`): the Gaussian ensemble of
  `mobody.dynamics.gaussian` trained on D_src ∪ D_trg (or loaded from its cache), and the pooled
  real buffer.
- **every `rollout_period` (1,000) steps, inside the compiled chunk**: `rollout_starts` (50,000)
  start states drawn from the real data, rolled out `rollout_length` steps with the *stochastic*
  SAC policy; each row's next state and reward come from one random elite's Gaussian, the reward
  is r^ - penalty * max_k ||sigma_k||; terminated branches stop (the task's termination rule of
  `mobody.dynamics.termination`); every transition goes to a FIFO model buffer of
  rollout_starts x rollout_length x model_retain_epochs rows.
- **every step**: SAC with automatic entropy tuning (`mobody.sac`, OfflineRL-Kit's
  settings: actor lr 1e-4 with a cosine schedule stepped every 1,000 steps, alpha lr 1e-4,
  alpha clamped to <= 1) on 256 rows, `real_ratio` of them real (12) and the rest model rows
  (244). `balanced_real` splits the real part equally between source and target (the ODRL
  128/128 convention scaled down) instead of sampling the pooled data.

Defaults: penalty 5 and rollout length 1, inside the paper's MOPO grid (penalty 1, 5 or 10;
rollout length 1, 2 or 3), which the paper tunes per task and does not report per task. (The
paper's rule of thumb of 5 is for MOBODY's own β, not for MOPO.) OfflineRL-Kit's defaults are
penalty 2.5 and length 1; its per-dataset suggestions are length 5 with penalty 0.5 / 5 / 0.5
for halfcheetah / hopper / walker2d medium. Each refresh's mean uncertainty and penalty over the
rows it kept are logged (`rollout_uncertainty`, `rollout_penalty`). Deviations are listed in
docs/fidelity.md and docs/mopo.md.
"""

from __future__ import annotations

import dataclasses
import math

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mobody import model_buffer, sac
from mobody.algos.base import Spec, concat
from mobody.checks import Checked, ConfigError
from mobody.dynamics import gaussian, termination

NAME = "mopo"


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    penalty: float = 5.0
    """Reward penalty coefficient in r~ = r^ - penalty * u (paper grid 1, 5, 10)."""
    rollout_length: int = 1
    """Model steps per rollout (paper grid 1, 2, 3)."""
    rollout_period: int = 1_000
    """Gradient steps between rollouts (OfflineRL-Kit's rollout_freq)."""
    rollout_starts: int = 50_000
    """Start states of each rollout, drawn from the real data (rollout_batch_size)."""
    model_retain_epochs: int = 5
    """Model buffer capacity in rollouts: rollout_starts * rollout_length * this rows."""
    batch_size: int = 256
    """Rows per SAC step, real and model together."""
    real_ratio: float = 0.05
    """Fraction of real rows in a batch: int(batch_size * real_ratio) real, the rest model rows."""
    balanced_real: bool = False
    """Draw the real rows half from source, half from target (else uniformly from the pooled data)."""
    sac: sac.Config = sac.Config(actor_lr=1e-4, alpha_lr=1e-4, max_alpha=1.0)
    """The policy learner (OfflineRL-Kit: actor lr 1e-4, critic lr 3e-4, alpha lr 1e-4, alpha <= 1)."""
    actor_cosine: bool = True
    """Anneal the actor lr to 0 over the run by a cosine stepped once per `epoch_steps` steps."""
    epoch_steps: int = 1_000
    """Steps of one OfflineRL-Kit epoch (the actor-lr schedule's step)."""
    dynamics: gaussian.Config = gaussian.Config()
    """The Gaussian ensemble (see docs/mopo.md)."""
    dynamics_seed: int = 0
    """Seed of dynamics training (the model is cached per config, data and seed)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rollout_length < 1 or self.rollout_period < 1 or self.rollout_starts < 1:
            raise ConfigError("rollout_length, rollout_period and rollout_starts must be >= 1")
        if not 0.0 <= self.real_ratio < 1.0:
            raise ConfigError(f"real_ratio must be in [0, 1), got {self.real_ratio}")

    @property
    def real_batch(self) -> int:
        """Real rows per step (OfflineRL-Kit: int(256 * 0.05) = 12)."""
        return int(self.batch_size * self.real_ratio)

    @property
    def model_batch(self) -> int:
        """Model rows per step (244 by default)."""
        return self.batch_size - self.real_batch

    @property
    def model_buffer_size(self) -> int:
        return self.rollout_starts * self.rollout_length * self.model_retain_epochs


class State(flax.struct.PyTreeNode):
    agent: sac.State
    buffer: model_buffer.ModelBuffer
    refresh: dict
    """The last rollout refresh's means over the rows it kept: `uncertainty` u and `penalty`
    (penalty * u), logged every step as OfflineRL-Kit logs them per rollout."""


def actor_lr(config: Config, total_steps: int) -> float | optax.Schedule:
    """The actor's learning rate: PyTorch CosineAnnealingLR(T_max = epochs) stepped per epoch."""
    if not config.actor_cosine:
        return config.sac.actor_lr
    epochs = max(math.ceil(total_steps / config.epoch_steps), 1)
    cosine = optax.cosine_decay_schedule(config.sac.actor_lr, epochs)
    return lambda count: cosine(count // config.epoch_steps)


def _agent(config: Config, spec: Spec) -> sac.SAC:
    return sac.SAC(config.sac, spec.obs_dim, spec.act_dim, actor_lr=actor_lr(config, spec.total_steps))


def draws(config: Config) -> dict:
    n = config.real_batch
    if config.balanced_real:
        return {"source": ("source", n // 2), "target": ("target", n - n // 2)}
    return {"real": ("real", n)}


def period(config: Config) -> int:
    return config.rollout_period


def step_count(state: State) -> jax.Array:
    return state.agent.step


def init(config: Config, spec: Spec, key: jax.Array) -> State:
    return State(
        agent=_agent(config, spec).init(key),
        buffer=model_buffer.empty(config.model_buffer_size, spec.obs_dim, spec.act_dim),
        refresh={"uncertainty": jnp.zeros(()), "penalty": jnp.zeros(())},
    )


# --- setup: the pooled real buffer and the dynamics model ---


def real_buffers(config: Config, buffers: dict) -> dict:
    """The buffers a run samples: `real` (source rows, then target rows: rollout starts and the
    default real rows), plus `source` and `target` when `balanced_real`."""
    pooled = {k: jnp.concatenate([buffers["source"][k], buffers["target"][k]]) for k in buffers["source"]}
    kept = {name: buffers[name] for name in ("source", "target")} if config.balanced_real else {}
    return kept | {"real": pooled}


def artifacts(config: Config) -> dict:
    """The Gaussian ensemble on D_src ∪ D_trg (`mobody.dynamics.gaussian`), trained once per
    config, data and `dynamics_seed` by the engine, and cached."""
    return {"dynamics": gaussian.GaussianArtifact(config.dynamics, config.dynamics_seed)}


def setup(config: Config, spec: Spec, buffers: dict, models: dict, key: jax.Array) -> dict:
    return real_buffers(config, buffers)


# --- periodic: model rollouts into the FIFO buffer ---


def periodic(config: Config, spec: Spec, state: State, buffers: dict, models: dict, key: jax.Array) -> State:
    """Roll the current stochastic policy out in the model from real start states."""
    agent = _agent(config, spec)
    dynamics = models["dynamics"]
    done_fn = termination(spec.task)
    real = buffers["real"]
    start_key, rollout_key = jax.random.split(key)
    rows = jax.random.randint(start_key, (config.rollout_starts,), 0, real["rewards"].shape[0])
    obs = real["observations"][rows]
    alive = jnp.ones(config.rollout_starts, bool)
    buffer = state.buffer
    kept, total_uncertainty = jnp.zeros(()), jnp.zeros(())
    for t in range(config.rollout_length):  # a small static int (1-3)
        action_key, model_key = jax.random.split(jax.random.fold_in(rollout_key, t))
        act, _ = agent.sample_actions(state.agent.actor_params, obs, action_key)
        next_obs, reward, uncertainty = gaussian.step(dynamics, obs, act, model_key, penalty=config.penalty)
        kept = kept + alive.sum()
        total_uncertainty = total_uncertainty + jnp.where(alive, uncertainty, 0.0).sum()
        done = done_fn(next_obs)
        transitions = {
            "observations": obs,
            "actions": act,
            "rewards": reward,
            "next_observations": next_obs,
            "terminals": done.astype(jnp.float32),
        }
        buffer = model_buffer.insert(buffer, transitions, alive)
        alive, obs = alive & ~done, next_obs
    mean_uncertainty = total_uncertainty / jnp.maximum(kept, 1.0)
    refresh = {"uncertainty": mean_uncertainty, "penalty": config.penalty * mean_uncertainty}
    return state.replace(buffer=buffer, refresh=refresh)


# --- the per-step update ---


def update(config: Config, spec: Spec, state: State, batch: dict, key: jax.Array) -> tuple[State, dict]:
    sample_key, update_key = jax.random.split(key)
    model_rows = model_buffer.sample(state.buffer, sample_key, config.model_batch)
    mixed = concat(*(batch[name] for name in draws(config)), model_rows)
    agent, metrics = _agent(config, spec).update(state.agent, mixed, update_key)
    metrics = metrics | {
        "model_rows": state.buffer.size.astype(jnp.float32),
        "empty_model_buffer": model_buffer.is_empty(state.buffer).astype(jnp.float32),
        "model_reward": model_rows["rewards"].mean(),
        "rollout_uncertainty": state.refresh["uncertainty"],
        "rollout_penalty": state.refresh["penalty"],
    }
    return state.replace(agent=agent), metrics


def act(config: Config, spec: Spec, state: State, observations: jax.Array) -> jax.Array:
    """The deterministic policy tanh(mean) (evaluation)."""
    mean, _ = _agent(config, spec).actor.apply(state.agent.actor_params, observations)
    return jnp.tanh(mean)


def smoke(config: Config) -> Config:
    """A tiny configuration for tests and smoke runs (minutes -> seconds)."""
    return dataclasses.replace(
        config,
        sac=dataclasses.replace(config.sac, hidden_dims=(32, 32)),
        batch_size=64,
        rollout_period=100,
        rollout_starts=300,
        dynamics=gaussian.smoke_config(config.dynamics),
    )
