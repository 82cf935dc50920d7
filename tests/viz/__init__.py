"""Tests of `mpnet_jax.viz`."""
