"""GoalNet in JAX/Flax.

Importing the package changes nothing in the process (``os.environ`` included): the entry
points that run a model pick XLA:CPU's faster convolution library for its canvas
(``xla_defaults.apply``) before JAX starts its backend.
"""
