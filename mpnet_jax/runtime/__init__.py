"""The runtime layer: seeds, sharding, the progress watchdog, checkpointing and XLA workarounds.

Nothing here imports the rest of the project. Import the modules themselves
(`from mpnet_jax.runtime import seeds`); this package re-exports nothing, so
importing it loads neither JAX nor Orbax.
"""
