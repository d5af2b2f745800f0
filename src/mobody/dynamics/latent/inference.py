"""Using a trained model (spec §5): the jittable `step` and `predict` (termination is a shared module;
the model MSEs are `mobody.dynamics.scoring`).

`step(dynamics, obs, act, key)` for B rows, inference mode (z = mu), the target model by default:

1. mean_k = phi_T(mu_E(s) + psi_trg(mu_E(s), a)) for all E members, (E, B, obs);
2. std = the unbiased std over members per dim;
3. each row takes one elite uniformly at random and that elite's noisy sample mean_k + std * eps;
4. reward = the mean of all E members' reward heads at (s, a, s'_sample);
5. uncertainty u = max_k || mean_k[:-1] - mean_j(mean_j[:-1]) ||_2 ("pairwise-diff", all members);
6. returned reward r~ = r - penalty u (`penalty` is required: MOBODY passes its `Config.penalty`,
   the authors' `--env_penalty_coef`; 0 gives the raw reward).

Deliberate deviations from the authors' code (DYN:193-265):

- only the chosen elite's noise is drawn (the authors draw it for every member and keep one; the
  same distribution);
- `drop_last_dim=True` keeps the authors' `[..., :-1]` slice in the uncertainty (bug B3: a
  leftover reward column), `False` uses the whole state;
- the divergence guard of the authors' halfcheetah and walker2d termination functions is in
  `mobody.dynamics.termination`, shared with MOPO's rollouts.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from mobody.dynamics.latent.config import LatentInfo
from mobody.dynamics.latent.model import LatentModel, Params


class LatentDynamics(flax.struct.PyTreeNode):
    """A trained model for `step`: parameters and elites (pytree leaves) plus the static blocks."""

    params: Params
    elites: jax.Array
    """(num_elites,) int32 member indices."""
    model: LatentModel = flax.struct.field(pytree_node=False)


def make_dynamics(params: Params, info: LatentInfo) -> LatentDynamics:
    model = LatentModel(info.config, info.obs_dim, info.act_dim)
    params = jax.tree.map(jnp.asarray, params)
    return LatentDynamics(params=params, elites=jnp.asarray(info.elites, dtype=jnp.int32), model=model)


class StepDetails(NamedTuple):
    """Everything `step` computes, for tests and diagnostics."""

    means: jax.Array
    """(E, B, obs) every member's inference-mode prediction."""
    std: jax.Array
    """(B, obs) unbiased std over members."""
    member: jax.Array
    """(B,) the elite each row sampled from."""
    noise: jax.Array
    """(B, obs) the standard-normal draw scaled by std."""
    next_obs: jax.Array
    """(B, obs) means[member] + std * noise."""
    raw_reward: jax.Array
    """(B,) mean over all members' reward heads at (s, a, next_obs)."""
    uncertainty: jax.Array
    """(B,) pairwise-diff uncertainty."""
    reward: jax.Array
    """(B,) raw_reward - penalty * uncertainty."""


def pairwise_diff_uncertainty(means: jax.Array, drop_last_dim: bool = True) -> jax.Array:
    """max_k || m_k - mean_j m_j ||_2 over members of (E, B, obs) predictions -> (B,).

    `drop_last_dim=True` is the authors' `[..., :-1]` slice (bug B3).
    """
    if drop_last_dim:
        means = means[..., :-1]
    deviation = means - jnp.mean(means, axis=0, keepdims=True)
    return jnp.max(jnp.linalg.norm(deviation, axis=-1), axis=0)


def step_details(
    dynamics: LatentDynamics,
    obs: jax.Array,
    act: jax.Array,
    key: jax.Array,
    *,
    penalty: float,
    drop_last_dim: bool = True,
    domain: str = "target",
) -> StepDetails:
    """`step` with its intermediate values (one block of rows)."""
    latent, _ = dynamics.model.encode(dynamics.params, obs)
    return _details_from_latent(dynamics, latent, obs, act, key, penalty, drop_last_dim, domain)


def _details_from_latent(
    dynamics: LatentDynamics, latent, obs, act, key, penalty: float, drop_last_dim: bool, domain: str
) -> StepDetails:
    """The step after phi_E: `latent` is mu_E(obs), (E, B, d_z)."""
    model, params = dynamics.model, dynamics.params
    means = model.decode(params, model.next_latent(params, latent, act, domain))
    std = jnp.std(means, axis=0, ddof=1)
    member_key, noise_key = jax.random.split(key)
    rows = obs.shape[0]
    member = dynamics.elites[jax.random.randint(member_key, (rows,), 0, dynamics.elites.shape[0])]
    noise = jax.random.normal(noise_key, std.shape, std.dtype)
    next_obs = means[member, jnp.arange(rows)] + std * noise
    raw_reward = jnp.mean(model.reward(params, obs, act, next_obs), axis=0)
    uncertainty = pairwise_diff_uncertainty(means, drop_last_dim)
    reward = raw_reward - penalty * uncertainty
    return StepDetails(means, std, member, noise, next_obs, raw_reward, uncertainty, reward)


BLOCK_ROWS = 512
"""Rows per block of a large `step`: the (E, B, 256) activations of a block stay in cache, which
made a 100k-row step about 20% faster on a 2-core CPU than one call on all rows (blocks of
512, 1024 and 4096 rows measured; 256 was no faster)."""

StepResult = tuple[jax.Array, jax.Array, jax.Array]
"""(next_obs (B, obs), penalised reward (B,), uncertainty (B,))."""


def step_actions(
    dynamics: LatentDynamics,
    obs: jax.Array,
    actions: tuple[jax.Array, ...],
    key: jax.Array,
    *,
    penalty: float,
    drop_last_dim: bool = True,
    domain: str = "target",
    block_rows: int = BLOCK_ROWS,
) -> tuple[StepResult, ...]:
    """`step` from the same states with several action sets, phi_E(s) computed once; one result
    per action set, each with its own key.

    More than `block_rows` rows run as a `lax.map` over blocks (the last one padded), each block
    with its own key: the same distribution as one call, another random stream.
    """

    def one_block(obs, actions, key):
        latent, _ = dynamics.model.encode(dynamics.params, obs)
        keys = (key,) if len(actions) == 1 else tuple(jax.random.split(key, len(actions)))
        results = []
        for act, k in zip(actions, keys, strict=True):
            d = _details_from_latent(dynamics, latent, obs, act, k, penalty, drop_last_dim, domain)
            results.append((d.next_obs, d.reward, d.uncertainty))
        return tuple(results)

    rows = obs.shape[0]
    if rows <= block_rows:
        return one_block(obs, actions, key)
    blocks = -(-rows // block_rows)

    def split(x):
        x = jnp.pad(x, ((0, blocks * block_rows - rows),) + ((0, 0),) * (x.ndim - 1))
        return x.reshape(blocks, block_rows, *x.shape[1:])

    out = jax.lax.map(
        lambda xs: one_block(*xs), (split(obs), tuple(map(split, actions)), jax.random.split(key, blocks))
    )
    return jax.tree.map(lambda x: x.reshape(blocks * block_rows, *x.shape[2:])[:rows], out)


def step(
    dynamics: LatentDynamics,
    obs: jax.Array,
    act: jax.Array,
    key: jax.Array,
    *,
    penalty: float,
    drop_last_dim: bool = True,
    domain: str = "target",
    block_rows: int = BLOCK_ROWS,
) -> StepResult:
    """One model step for (B, obs) states and (B, act) actions -> (next_obs, penalised reward, u).

    Jittable; the reward is r - penalty u (penalty=0 for the raw reward). `domain="source"` uses psi_src.
    Up to `block_rows` rows it is `step_details` with the same key (see `step_actions`).
    """
    (result,) = step_actions(
        dynamics,
        obs,
        (act,),
        key,
        penalty=penalty,
        drop_last_dim=drop_last_dim,
        domain=domain,
        block_rows=block_rows,
    )
    return result


def predict(dynamics: LatentDynamics, obs, act, key, mode: str) -> jax.Array:
    """Next states (B, obs): `sample`, what `step` returns (a noisy elite sample, as the authors'
    eval diagnostics); `elite_mean`, the mean of the elites' predictions. For
    `mobody.dynamics.scoring`'s MSEs."""
    if mode == "sample":
        return step(dynamics, obs, act, key, penalty=0.0)[0]
    if mode == "elite_mean":
        means = dynamics.model.predict(dynamics.params, obs, act)
        return jnp.mean(means[dynamics.elites], axis=0)
    raise ValueError(f"mode must be 'sample' or 'elite_mean', got {mode!r}")


def policy_value(
    dynamics: LatentDynamics, policy, observations, horizon: int, discount: float, done, key: jax.Array
) -> dict:
    """The policy's discounted return in the model: from each of `observations` (B, obs), `horizon`
    steps of its deterministic actions (`policy`, jittable) through the model (sampled members,
    raw rewards), stopped at the env's termination rule `done` (jittable next_obs -> bool).
    {"value": mean over starts, "disagreement": the ensemble's mean uncertainty u over the steps
    taken (how far the rollouts left what the model knows)}."""

    @jax.jit
    def run(observations, key):
        def body(carry, k):
            obs, alive, total, weight, u_sum, steps = carry
            next_obs, reward, u = step(dynamics, obs, policy(obs), k, penalty=0.0)
            total = total + alive * weight * reward
            u_sum, steps = u_sum + (alive * u).sum(), steps + alive.sum()
            alive = alive * (1.0 - done(next_obs).astype(jnp.float32))
            return (next_obs, alive, total, weight * discount, u_sum, steps), None

        ones = jnp.ones(observations.shape[0])
        init = (observations, ones, jnp.zeros_like(ones), jnp.ones(()), jnp.zeros(()), jnp.zeros(()))
        (_, _, total, _, u_sum, steps), _ = jax.lax.scan(body, init, jax.random.split(key, horizon))
        return total.mean(), u_sum / jnp.maximum(steps, 1.0)

    value, disagreement = run(jnp.asarray(observations, jnp.float32), key)
    return {"value": float(value), "disagreement": float(disagreement)}
