"""The robots: four locomotion robots on Gymnasium v5, with ODRL parity options, and the Adroit
hand's pen and door tasks (`envs/adroit.py`).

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
import xml.etree.ElementTree as ET
from collections.abc import Callable

import gymnasium
import numpy as np
from gymnasium.envs.mujoco import mujoco_env
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv
from gymnasium.utils import EzPickle

from mobody.envs import adroit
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
        EzPickle.__init__(self, xml_file=xml_file, healthy_reward=healthy_reward, **kwargs)


class Hopper(_ODRLParity, HopperEnv):
    def __init__(self, xml_file: str, healthy_reward: str = "v3", **kwargs):
        self._set_healthy_reward_semantics(healthy_reward)
        super().__init__(xml_file=xml_file, **kwargs)
        EzPickle.__init__(self, xml_file=xml_file, healthy_reward=healthy_reward, **kwargs)


class Walker2d(_ODRLParity, Walker2dEnv):
    def __init__(self, xml_file: str, healthy_reward: str = "v3", **kwargs):
        self._set_healthy_reward_semantics(healthy_reward)
        super().__init__(xml_file=xml_file, **kwargs)
        EzPickle.__init__(self, xml_file=xml_file, healthy_reward=healthy_reward, **kwargs)


class Ant(_ODRLParity, AntEnv):
    def __init__(self, xml_file: str, healthy_reward: str = "v3", ant_obs_dim: int = ANT_OBS_DIM, **kwargs):
        if ant_obs_dim not in (ANT_OBS_DIM, ANT_ODRL_OBS_DIM):
            raise MobodyError(f"ant_obs_dim must be {ANT_OBS_DIM} or {ANT_ODRL_OBS_DIM}, not {ant_obs_dim!r}")
        self._set_healthy_reward_semantics(healthy_reward)
        self._obs_padding = ant_obs_dim - ANT_OBS_DIM
        kwargs.setdefault("include_cfrc_ext_in_observation", False)
        kwargs.setdefault("contact_cost_weight", 0.0)
        super().__init__(xml_file=xml_file, **kwargs)
        EzPickle.__init__(
            self, xml_file=xml_file, healthy_reward=healthy_reward, ant_obs_dim=ant_obs_dim, **kwargs
        )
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
    """The asset file the shifts edit (for Walker2d the non-v5 file, see module doc)."""
    obs_dim: int
    act_dim: int
    episode_steps: int = EPISODE_STEPS
    """The time limit of the task's episodes (source and target domains)."""
    imported_episode_steps: int = EPISODE_STEPS
    """Episode length of the D4RL/ODRL files of this robot, from which an import without a
    `timeouts` key infers time limits (D4RL's pen-v0 files: 100 steps, where the envs run 200)."""
    assets: Callable[[], str] = dataclasses.field(default=lambda: GYMNASIUM_ASSETS, repr=False)
    """The folder of `base_xml` and the files it includes (looked up only when a model is built)."""

    @property
    def base_xml_path(self) -> str:
        return os.path.join(self.assets(), self.base_xml)

    def base_root(self) -> ET.Element:
        """The base MJCF as one tree: `<include>`s inlined, mesh and texture folders made absolute,
        so the edited model can be written anywhere and still load."""
        return _resolved(self.base_xml_path)


def _resolved(path: str) -> ET.Element:
    folder = os.path.dirname(path)
    root = ET.parse(path).getroot()
    _inline_includes(root, folder)
    for compiler in root.iter("compiler"):
        for attribute in ("meshdir", "texturedir", "assetdir"):
            if attribute in compiler.attrib:
                compiler.set(attribute, os.path.join(folder, compiler.get(attribute)))
    return root


def _inline_includes(parent: ET.Element, folder: str) -> None:
    """Replace each `<include file=.../>` by the children of that file's root, as MuJoCo does."""
    for index, child in reversed(list(enumerate(parent))):
        if child.tag == "include":
            included = ET.parse(os.path.join(folder, child.get("file"))).getroot()
            _inline_includes(included, folder)
            parent[index : index + 1] = list(included)
        else:
            _inline_includes(child, folder)


def _adroit_robot(name: str, env_class: type, obs_dim: int, act_dim: int) -> Robot:
    return Robot(
        name,
        env_class,
        f"adroit_{name}.xml",
        obs_dim,
        act_dim,
        episode_steps=adroit.ADROIT_EPISODE_STEPS,
        imported_episode_steps=adroit.D4RL_EPISODE_STEPS[name],
        assets=adroit.assets_dir,
    )


ROBOTS = {
    "halfcheetah": Robot("halfcheetah", HalfCheetah, "half_cheetah.xml", 17, 6),
    "hopper": Robot("hopper", Hopper, "hopper.xml", 11, 3),
    "walker2d": Robot("walker2d", Walker2d, "walker2d.xml", 17, 6),
    "ant": Robot("ant", Ant, "ant.xml", ANT_OBS_DIM, 8),
    "pen": _adroit_robot("pen", adroit.AdroitPen, 45, 24),
    "door": _adroit_robot("door", adroit.AdroitDoor, 39, 28),
}
LOCOMOTION_ROBOTS = ("halfcheetah", "hopper", "walker2d", "ant")
ADROIT_ROBOTS = ("pen", "door")
