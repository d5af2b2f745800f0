"""MOBODY's latent ensemble dynamics model (spec `mobody.md` §2): blocks, ensemble apply.

Per member k of E (default 7), all blocks Swish MLPs:

- state encoder phi_E: s -> (mu, logvar) of a d_z = 16 latent, z_s = mu + exp(logvar/2) eps in
  training, z_s = mu at inference;
- action encoders psi_src, psi_trg: (z_s, a) -> 2 d_z, of which the first d_z are used; the next
  latent is z_s + psi_d(z_s, a);
- transition/decoder phi_T: z -> s' (absolute next state). phi_T(phi_E(s)) is the "cycle"
  reconstruction of s;
- reward r(s, a, s'): -> (mean, logvar); only the mean is used.

The members are stacked: every parameter has a leading axis of size E and the blocks are applied
with `jax.vmap` over it. A 2-D input (B, d) goes to every member, a 3-D input (E, B, d) gives each
member its own rows (the authors' EnsembleLinear convention).

Deliberate deviations from the authors' code (MOD, DYN):

- no StandardScaler: the authors' scaler is forced to identity, so none is kept (same results);
- the unused action decoders, logvar bounds, weight-decay bookkeeping and the `saved_*`
  snapshot parameters are not built (no effect on results);
- the reward head's logvar is returned raw (the authors soft-clamp it, but never use it).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from mobody.dynamics.ensemble import MemberMLP, init_member_blocks
from mobody.dynamics.latent.config import DOMAINS, Config

Params = dict[str, Any]
"""Block name -> stacked flax variables (leading member axis)."""


@dataclasses.dataclass(frozen=True)
class LatentModel:
    """The blocks of a config at given dims; hashable, so it can be a static jit argument."""

    config: Config
    obs_dim: int
    act_dim: int

    def blocks(self) -> dict[str, tuple[MemberMLP, int]]:
        """Block name -> (module, input dim)."""
        c, dz = self.config, self.config.latent_dim
        action = (MemberMLP(c.action_encoder_hidden, 2 * dz), dz + self.act_dim)
        blocks = {"encoder": (MemberMLP(c.encoder_hidden, 2 * dz), self.obs_dim)}
        if c.single_action_encoder:
            blocks["action"] = action
        else:
            blocks["action_source"] = action
            blocks["action_target"] = action
        blocks["transition"] = (MemberMLP(c.transition_hidden, self.obs_dim), dz)
        blocks["reward"] = (MemberMLP(c.reward_hidden, 2), 2 * self.obs_dim + self.act_dim)
        return blocks

    def action_block(self, domain: str) -> str:
        """Parameter key of the action encoder a domain uses."""
        if domain not in DOMAINS:
            raise ValueError(f"domain must be one of {DOMAINS}, got {domain!r}")
        return "action" if self.config.single_action_encoder else f"action_{domain}"

    def init(self, key: jax.Array) -> Params:
        """Independent initialisation of every block of every member.

        Drawn on the host from a concrete key (not traceable inside jit); deterministic in the key.
        """
        return _init(self, key)

    def apply_block(self, params: Params, name: str, x: jax.Array) -> jax.Array:
        """Block `name` of every member: (B, d) is broadcast, (E, B, d) is per member -> (E, B, out)."""
        module = self.blocks()[name][0]
        return jax.vmap(module.apply, in_axes=(0, 0 if x.ndim == 3 else None))(params[name], x)

    def _members(self, x: jax.Array) -> jax.Array:
        e = self.config.num_members
        return x if x.ndim == 3 else jnp.broadcast_to(x, (e, *x.shape))

    def encode(self, params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """phi_E: (mu, logvar), each (E, B, d_z). logvar is not clamped (as the authors)."""
        out = self.apply_block(params, "encoder", obs)
        return out[..., : self.config.latent_dim], out[..., self.config.latent_dim :]

    def action_effect(self, params: Params, z: jax.Array, act: jax.Array, domain: str) -> jax.Array:
        """psi_d(z, a): the first d_z outputs (the authors discard the "logvar" half)."""
        x = jnp.concatenate([self._members(z), self._members(act)], axis=-1)
        return self.apply_block(params, self.action_block(domain), x)[..., : self.config.latent_dim]

    def decode(self, params: Params, z: jax.Array) -> jax.Array:
        """phi_T: latent -> absolute state, (E, B, obs_dim)."""
        return self.apply_block(params, "transition", z)

    def next_latent(self, params: Params, z: jax.Array, act: jax.Array, domain: str) -> jax.Array:
        return z + self.action_effect(params, z, act, domain)

    def reward(self, params: Params, obs: jax.Array, act: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Every member's reward mean r(s, a, s') -> (E, B)."""
        if obs.ndim == act.ndim == next_obs.ndim == 2:
            x = jnp.concatenate([obs, act, next_obs], axis=-1)
        else:
            x = jnp.concatenate([self._members(obs), self._members(act), self._members(next_obs)], axis=-1)
        return self.apply_block(params, "reward", x)[..., 0]

    def predict(self, params: Params, obs: jax.Array, act: jax.Array, domain: str = "target") -> jax.Array:
        """Inference-mode next state of every member (z_s = mu): (E, B, obs_dim)."""
        mu, _ = self.encode(params, obs)
        return self.decode(params, self.next_latent(params, mu, act, domain))


def _init(model: LatentModel, key: jax.Array) -> Params:
    return init_member_blocks(model.blocks(), model.config.num_members, key)
