"""Tests of `mpnet_jax.worlds`."""
