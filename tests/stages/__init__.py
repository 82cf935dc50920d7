"""Tests of `mpnet_jax.stages`."""
