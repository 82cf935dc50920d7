"""Tests of `mpnet_jax.core`."""
