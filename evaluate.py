"""The card's entry point of sphere_jax/cli/evaluate.py in a checkout; installed, the same
tool is `sphere-jax evaluate` or `python -m sphere_jax.cli.evaluate`. `--help` lists its flags."""

from sphere_jax.cli import evaluate

if __name__ == "__main__":
  evaluate.main()
