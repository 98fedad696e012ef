"""GoalNet in JAX/Flax. Importing the package sets the fast XLA:CPU defaults (``xla_defaults``)."""

from goalnet_jax import xla_defaults

xla_defaults.apply()
