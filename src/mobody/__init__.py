"""mobody: off-dynamics offline reinforcement learning (MOBODY and baselines) in JAX."""

__version__ = "0.1.0"
