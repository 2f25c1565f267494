"""Test set-up: four virtual CPU devices for the multi-device tests.

The device count must be set before any JAX backend exists, so it happens here, at
collection time, before any test module touches jax.
"""

import jax

jax.config.update("jax_num_cpu_devices", 4)
