"""Tests of `mpnet_jax.runtime`."""
