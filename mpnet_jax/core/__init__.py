"""The pure math layer: splines, rollout, losses, metrics, nearest points, models, meta-learning.

No I/O, no flags, no logging, no global state: every function is safe under
`jit`, `vmap` and `grad`, and validates its inputs at the host boundary.
Import the modules themselves (`from mpnet_jax.core import splines`).
"""
