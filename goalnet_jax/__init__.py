"""GoalNet in JAX/Flax.

Importing the package changes nothing in the process (``os.environ`` included): the entry
points that run a model pick XLA:CPU's faster convolution library for its canvas, and make
glibc keep the memory XLA frees (``xla_defaults.apply``, ``host_memory``), before JAX starts
its backend.
"""
