"""mopa_jax: Motion Planner Augmented RL (Yamada et al., CoRL 2020) on JAX + MuJoCo MJX."""

__version__ = "0.1.0"
