"""The test suite; its folders mirror the subpackages of `mpnet_jax` (and `experiments/`)."""
