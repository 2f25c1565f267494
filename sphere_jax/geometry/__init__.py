"""Pure-jnp geometry, one example at a time: callers jax.vmap over the batch."""
