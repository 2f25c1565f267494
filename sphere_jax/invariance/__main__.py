"""`python -m sphere_jax.invariance`: the tool sphere_jax/cli/invariance.py."""

from sphere_jax.cli import invariance

if __name__ == "__main__":
  invariance.main()
