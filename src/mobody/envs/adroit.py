"""Adroit pen and door (ODRL = D4RL v0 behaviour) on Gymnasium's `MujocoEnv`.

The models are Gymnasium-Robotics' own Adroit MJCF files (its `adroit_model.xml` is ODRL's
`adroit.xml`); the shifts edit them in code (`shifts.broken_joint_edits`,
`shifts.shrink_finger_edits`). The env classes follow ODRL's `PenEnvV0` / `DoorEnvV0` (spec
`odrl-envs.md` §3.4, §6.3), where Gymnasium-Robotics' `AdroitHand*-v1` differ:

- pen: the episode **terminates when the pen is dropped** (object z < 0.075), as in ODRL/D4RL;
  Gymnasium-Robotics never terminates.
- door: the **corrected reward** -0.1 ||palm - handle|| (Gymnasium-Robotics' door v1 flips the
  sign of that term; its v2, which fixes it, is not released as of 1.4.2). Never terminates.
- both take the model file as a parameter (Gymnasium-Robotics hard-codes its path).

Everything else is the same: the observation layouts (pen 45, door 39), the actuator gain/bias
overrides, actions in [-1, 1] mapped to each actuator's ctrlrange, frame_skip 5, the resets
(pen target roll/pitch U(+-1); door frame position), 200-step episodes.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.utils import EzPickle

from mobody.errors import MobodyError

ADROIT_EPISODE_STEPS = 200
"""ODRL's shifted pen and door envs (and D4RL door); D4RL's source `pen-*-v0` uses 100."""
D4RL_EPISODE_STEPS = {"pen": 100, "door": 200}
"""Episode length of D4RL's Adroit v0 files (what their imports infer time limits from)."""
PEN_DROP_HEIGHT = 0.075
"""The pen counts as dropped (reward -5, episode over) when its z is below this."""
PEN_Z_INDEX = 26
"""Where the pen's z sits in the 45-dim observation: qpos[:-6] (24), pen position (3), pen
velocity (6), pen orientation (3), target orientation (3), pen - goal (3), orientation difference (3)."""
PEN_ORIENTATION, TARGET_ORIENTATION, PEN_MINUS_GOAL = slice(33, 36), slice(36, 39), slice(39, 42)
DOOR_HINGE_INDEX = 28
"""Door's 39-dim observation: qpos[1:-2] (27), latch, hinge, palm (3), handle (3), palm - handle
(3), open flag."""
PALM_MINUS_HANDLE = slice(35, 38)

FRAME_SKIP = 5
_CAMERA = {"distance": 1.0, "azimuth": 90.0}


def assets_dir() -> str:
    """Gymnasium-Robotics' Adroit asset folder (found without importing the package)."""
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or not found.submodule_search_locations:
        raise MobodyError(
            "Adroit tasks need gymnasium-robotics (a mobody dependency): pip install gymnasium-robotics"
        )
    return os.path.join(found.submodule_search_locations[0], "envs", "assets", "adroit_hand")


def euler2quat(euler: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of extrinsic x-y-z Euler angles (D4RL's `quatmath`; MuJoCo's "xyz")."""
    ai, aj, ak = euler[2] / 2, -euler[1] / 2, euler[0] / 2
    si, sj, sk = np.sin(ai), np.sin(aj), np.sin(ak)
    ci, cj, ck = np.cos(ai), np.cos(aj), np.cos(ak)
    cc, cs, sc, ss = ci * ck, ci * sk, si * ck, si * sk
    return np.array([cj * cc + sj * ss, cj * cs - sj * sc, -(cj * ss + sj * cc), cj * sc - sj * cs])


class _AdroitHand(MujocoEnv, EzPickle):
    """The hand both tasks share: position actuators re-gained as ODRL/D4RL do, actions in [-1, 1]."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 100}
    obs_dim: int

    def __init__(self, xml_file: str, **kwargs):
        space = spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float64)
        MujocoEnv.__init__(
            self, xml_file, FRAME_SKIP, observation_space=space, default_camera_config=_CAMERA, **kwargs
        )
        EzPickle.__init__(self, xml_file, **kwargs)
        model = self.model
        wrist = [model.actuator(name).id for name in ("A_WRJ1", "A_WRJ0")]
        fingers = range(model.actuator("A_FFJ3").id, model.actuator("A_THJ0").id + 1)
        for ids, gain in ((range(wrist[0], wrist[1] + 1), 10.0), (fingers, 1.0)):
            model.actuator_gainprm[ids, :3] = (gain, 0.0, 0.0)
            model.actuator_biasprm[ids, :3] = (0.0, -gain, 0.0)
        self.act_mid = model.actuator_ctrlrange.mean(axis=1)
        self.act_rng = 0.5 * (model.actuator_ctrlrange[:, 1] - model.actuator_ctrlrange[:, 0])
        self.action_space = spaces.Box(-1.0, 1.0, (model.nu,), np.float32)

    def _actuate(self, action) -> None:
        action = np.clip(action, -1.0, 1.0)
        self.do_simulation(self.act_mid + action * self.act_rng, self.frame_skip)


class AdroitPen(_AdroitHand):
    """Reorient the pen to the target's orientation; ends when the pen is dropped (ODRL/D4RL)."""

    obs_dim = 45

    def __init__(self, xml_file: str, **kwargs):
        super().__init__(xml_file, **kwargs)
        self._target = self.model.body("target").id
        self._pen = self.model.body("Object").id
        self._goal = self.model.site("eps_ball").id
        self._ends = [
            self.model.site(n).id for n in ("object_top", "object_bottom", "target_top", "target_bottom")
        ]
        self.pen_length = self.tar_length = 1.0  # set on reset, from the sites of the placed pen

    def _measure_lengths(self) -> None:
        top, bottom, t_top, t_bottom = (self.data.site_xpos[i] for i in self._ends)
        self.pen_length = float(np.linalg.norm(top - bottom))
        self.tar_length = float(np.linalg.norm(t_top - t_bottom))

    def _orientations(self):
        top, bottom, t_top, t_bottom = (self.data.site_xpos[i] for i in self._ends)
        return (top - bottom) / self.pen_length, (t_top - t_bottom) / self.tar_length

    def step(self, action):
        self._actuate(action)
        obs = self._get_obs()  # the reward reads its terms from the observation (same floats)
        distance = float(np.linalg.norm(obs[PEN_MINUS_GOAL]))
        similarity = float(np.dot(obs[PEN_ORIENTATION], obs[TARGET_ORIENTATION]))
        reward = -distance + similarity
        if distance < 0.075 and similarity > 0.9:
            reward += 10.0
        if distance < 0.075 and similarity > 0.95:
            reward += 50.0
        dropped = bool(obs[PEN_Z_INDEX] < PEN_DROP_HEIGHT)
        if dropped:
            reward -= 5.0
        if self.render_mode == "human":
            self.render()
        success = distance < 0.075 and similarity > 0.95
        return obs, reward, dropped, False, {"success": success}

    def _get_obs(self):
        qpos = self.data.qpos.ravel()
        pen_pos = self.data.xpos[self._pen].ravel()
        goal = self.data.site_xpos[self._goal].ravel()
        pen_orien, target_orien = self._orientations()
        return np.concatenate(
            [
                qpos[:-6],
                pen_pos,
                self.data.qvel[-6:],
                pen_orien,
                target_orien,
                pen_pos - goal,
                pen_orien - target_orien,
            ]
        )

    def reset_model(self):
        roll_pitch = np.zeros(3)
        roll_pitch[0] = self.np_random.uniform(low=-1, high=1)
        roll_pitch[1] = self.np_random.uniform(low=-1, high=1)
        self.model.body_quat[self._target] = euler2quat(roll_pitch)
        self.set_state(self.init_qpos, self.init_qvel)  # mj_forward: the target's sites move too
        self._measure_lengths()
        return self._get_obs()


class AdroitDoor(_AdroitHand):
    """Undo the latch and swing the door open; never terminates."""

    obs_dim = 39

    def __init__(self, xml_file: str, **kwargs):
        super().__init__(xml_file, **kwargs)
        self._hinge = self.model.jnt_dofadr[self.model.joint("door_hinge").id]
        self._grasp = self.model.site("S_grasp").id
        self._handle = self.model.site("S_handle").id
        self._frame = self.model.body("frame").id

    def step(self, action):
        self._actuate(action)
        obs = self._get_obs()
        hinge = float(obs[DOOR_HINGE_INDEX])
        reward = -0.1 * float(np.linalg.norm(obs[PALM_MINUS_HANDLE]))
        reward += -0.1 * (hinge - 1.57) ** 2
        reward += -1e-5 * float(np.sum(self.data.qvel**2))
        reward += 2.0 * (hinge > 0.2) + 8.0 * (hinge > 1.0) + 10.0 * (hinge > 1.35)
        if self.render_mode == "human":
            self.render()
        return obs, reward, False, False, {"success": hinge >= 1.35}

    def _get_obs(self):
        qpos = self.data.qpos.ravel()
        handle = self.data.site_xpos[self._handle].ravel()
        palm = self.data.site_xpos[self._grasp].ravel()
        hinge = self.data.qpos[self._hinge]
        door_open = 1.0 if hinge > 1.0 else -1.0
        return np.concatenate([qpos[1:-2], [qpos[-1]], [hinge], palm, handle, palm - handle, [door_open]])

    def reset_model(self):
        self.model.body_pos[self._frame, 0] = self.np_random.uniform(low=-0.3, high=-0.2)
        self.model.body_pos[self._frame, 1] = self.np_random.uniform(low=0.25, high=0.35)
        self.model.body_pos[self._frame, 2] = self.np_random.uniform(low=0.252, high=0.35)
        self.set_state(self.init_qpos, self.init_qvel)
        return self._get_obs()
