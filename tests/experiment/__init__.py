"""Tests of `mpnet_jax.experiment`."""
