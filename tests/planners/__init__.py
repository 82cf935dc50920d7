"""Tests of `mpnet_jax.planners`."""
