"""Experiment programs: absl launchers over the `mpnet_jax` library."""
