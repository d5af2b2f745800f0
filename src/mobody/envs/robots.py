"""The four locomotion robots on Gymnasium v5, with ODRL parity options.

ODRL evaluated on gym 0.18.3 v3 classes. To match them on v5 (spec `odrl-envs.md` §6.2):

- healthy reward: v3 pays the +1 also on the terminating unhealthy step; v5 does not.
  `healthy_reward="v3"` (default) restores the v3 rule, `"v5"` keeps Gymnasium's.
- Ant: v3 under MuJoCo >= 2 had 84 always-zero contact-force dims and no contact cost. We
  drop the contact forces (27-dim obs) and the contact cost; `ant_obs_dim=111` pads 84 zeros
  so observations line up with D4RL/ODRL files.
- Walker2d: the v5 default `walker2d_v5.xml` changed the right foot's friction; we use the
  original `walker2d.xml`, which compiles identically to ODRL's base.
"""

from __future__ import annotations

import dataclasses
import os

import gymnasium
import numpy as np
from gymnasium.envs.mujoco import mujoco_env
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

from mobody.errors import MobodyError

GYMNASIUM_ASSETS = os.path.join(os.path.dirname(mujoco_env.__file__), "assets")
EPISODE_STEPS = 1000
HEALTHY_REWARD_SEMANTICS = ("v3", "v5")
ANT_ODRL_OBS_DIM = 111
ANT_OBS_DIM = 27


class _ODRLParity:
    """Mixin: v3 healthy-reward semantics on a v5 env (when asked for)."""

    def _set_healthy_reward_semantics(self, semantics: str) -> None:
        if semantics not in HEALTHY_REWARD_SEMANTICS:
            raise MobodyError(f"healthy_reward must be one of {HEALTHY_REWARD_SEMANTICS}, not {semantics!r}")
        self._v3_healthy_reward = semantics == "v3"

    @property
    def healthy_reward(self):
        if self._v3_healthy_reward:
            return float(self.is_healthy or self._terminate_when_unhealthy) * self._healthy_reward
        return super().healthy_reward


class HalfCheetah(HalfCheetahEnv):
    def __init__(self, xml_file: str, healthy_reward: str = "v3", **kwargs):
        if healthy_reward not in HEALTHY_REWARD_SEMANTICS:  # no healthy reward; still validate
            raise MobodyError(
                f"healthy_reward must be one of {HEALTHY_REWARD_SEMANTICS}, not {healthy_reward!r}"
            )
        super().__init__(xml_file=xml_file, **kwargs)


class Hopper(_ODRLParity, HopperEnv):
    def __init__(self, xml_file: str, healthy_reward: str = "v3", **kwargs):
        self._set_healthy_reward_semantics(healthy_reward)
        super().__init__(xml_file=xml_file, **kwargs)


class Walker2d(_ODRLParity, Walker2dEnv):
    def __init__(self, xml_file: str, healthy_reward: str = "v3", **kwargs):
        self._set_healthy_reward_semantics(healthy_reward)
        super().__init__(xml_file=xml_file, **kwargs)


class Ant(_ODRLParity, AntEnv):
    def __init__(self, xml_file: str, healthy_reward: str = "v3", ant_obs_dim: int = ANT_OBS_DIM, **kwargs):
        if ant_obs_dim not in (ANT_OBS_DIM, ANT_ODRL_OBS_DIM):
            raise MobodyError(f"ant_obs_dim must be {ANT_OBS_DIM} or {ANT_ODRL_OBS_DIM}, not {ant_obs_dim!r}")
        self._set_healthy_reward_semantics(healthy_reward)
        self._obs_padding = ant_obs_dim - ANT_OBS_DIM
        kwargs.setdefault("include_cfrc_ext_in_observation", False)
        kwargs.setdefault("contact_cost_weight", 0.0)
        super().__init__(xml_file=xml_file, **kwargs)
        if self._obs_padding:
            size = self.observation_space.shape[0] + self._obs_padding
            self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float64)

    def _get_obs(self):
        obs = super()._get_obs()
        if self._obs_padding:
            obs = np.concatenate([obs, np.zeros(self._obs_padding)])
        return obs


@dataclasses.dataclass(frozen=True)
class Robot:
    name: str
    env_class: type
    base_xml: str
    """Gymnasium asset the shifts edit (for Walker2d the non-v5 file, see module doc)."""
    obs_dim: int
    act_dim: int

    @property
    def base_xml_path(self) -> str:
        return os.path.join(GYMNASIUM_ASSETS, self.base_xml)


ROBOTS = {
    "halfcheetah": Robot("halfcheetah", HalfCheetah, "half_cheetah.xml", 17, 6),
    "hopper": Robot("hopper", Hopper, "hopper.xml", 11, 3),
    "walker2d": Robot("walker2d", Walker2d, "walker2d.xml", 17, 6),
    "ant": Robot("ant", Ant, "ant.xml", ANT_OBS_DIM, 8),
}
