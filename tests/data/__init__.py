"""Tests of `mpnet_jax.data`."""
