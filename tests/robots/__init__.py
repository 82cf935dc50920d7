"""Tests of `mpnet_jax.robots`."""
