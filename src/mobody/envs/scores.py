"""ODRL's reference returns (`envs/infos.py`, spec `odrl-envs.md` §4) and the normalized score.

normalized = 100 * (return - random) / (expert - random). Only the gravity and friction
expert returns of halfcheetah, walker2d and ant depend on the level; every other entry is
one constant per robot. The values are ODRL's, including its oddities (halfcheetah gravity
0.5 and 2.0 share 9509.15; halfcheetah friction 0.1 is 41696.5).
"""

from __future__ import annotations

RANDOM_RETURN = {
    "halfcheetah": -280.178953,
    "hopper": -26.3360015397715,
    "walker2d": 10.079455055289959,
    "ant": -325.6,
    "pen": -12.172796387517222,
    "door": -52.33817104624433,
}

# expert return of the kinematic / morph tasks (and of every hopper task)
DEFAULT_EXPERT_RETURN = {
    "halfcheetah": 12135.0,
    "hopper": 3234.3,
    "walker2d": 4592.3,
    "ant": 5139.832,
    "pen": 6408.3837890625,
    "door": 2880.5693087298737,
}

# (robot, shift, level) -> expert return, where it differs from the default
LEVEL_EXPERT_RETURN = {
    ("halfcheetah", "gravity", "0.1"): 2466.85,
    ("halfcheetah", "gravity", "0.5"): 9509.15,
    ("halfcheetah", "gravity", "2.0"): 9509.15,
    ("halfcheetah", "gravity", "5.0"): 3756.24,
    ("halfcheetah", "friction", "0.1"): 41696.546875,
    ("halfcheetah", "friction", "0.5"): 7357.0712890625,
    ("halfcheetah", "friction", "2.0"): 11255.9677734375,
    ("halfcheetah", "friction", "5.0"): 10199.3271484375,
    ("walker2d", "gravity", "0.1"): 2074.904,
    ("walker2d", "gravity", "0.5"): 5194.713,
    ("walker2d", "gravity", "2.0"): 5056.445,
    ("walker2d", "gravity", "5.0"): 3665.385,
    ("walker2d", "friction", "0.1"): 3360.181,
    ("walker2d", "friction", "0.5"): 4229.348,
    ("walker2d", "friction", "2.0"): 5180.044,
    ("walker2d", "friction", "5.0"): 4988.835,
    ("ant", "gravity", "0.1"): 2782.098,
    ("ant", "gravity", "0.5"): 4317.065,
    ("ant", "gravity", "2.0"): 6705.12,
    ("ant", "gravity", "5.0"): 6226.89,
    ("ant", "friction", "0.1"): 7938.962,
    ("ant", "friction", "0.5"): 8301.338,
    ("ant", "friction", "2.0"): 5167.376,
    ("ant", "friction", "5.0"): 4545.021,
}


def reference_returns(robot: str, shift: str, level: str) -> tuple[float, float]:
    """(random, expert) reference returns of one ODRL task."""
    expert = LEVEL_EXPERT_RETURN.get((robot, shift, level), DEFAULT_EXPERT_RETURN[robot])
    return RANDOM_RETURN[robot], expert


# D4RL's own reference returns (`d4rl/gym_mujoco/__init__.py`) and the normalized score of its
# medium-v2 datasets (spec `odrl-envs.md` §5.3): what "medium" means for locally built source data.
D4RL_REFERENCE_RETURNS = {
    "halfcheetah": (-280.178953, 12135.0),
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
}
D4RL_MEDIUM_SCORE = {"halfcheetah": 40.7, "hopper": 44.3, "walker2d": 62.1, "ant": 80.0}
