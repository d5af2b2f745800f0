"""Offline RL algorithms, one file each (see `mobody.algos.base` for the shared interface)."""

from mobody.algos import dara, iql, mobody, mopo, td3bc

ALGORITHMS = {module.NAME: module for module in (td3bc, iql, dara, mopo, mobody)}
