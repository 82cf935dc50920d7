"""mpnet_jax."""
