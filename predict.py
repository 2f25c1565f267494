"""The card's entry point of sphere_jax/cli/predict.py in a checkout; installed, the same
tool is `sphere-jax predict` or `python -m sphere_jax.cli.predict`. `--help` lists its flags."""

from sphere_jax.cli import predict

if __name__ == "__main__":
  predict.main()
