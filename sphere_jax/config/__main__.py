"""`python -m sphere_jax.config NAME|FILE[:ARG]`: the tool sphere_jax/cli/config.py."""

from sphere_jax.cli import config

if __name__ == "__main__":
  config.main()
