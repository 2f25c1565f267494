"""sphere-jax: SpherePose (ICLR 2025) category-level object pose estimation in JAX/Flax."""

__version__ = "0.1.0"
