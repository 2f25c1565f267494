"""The card's entry point of sphere_jax/cli/train.py in a checkout; installed, the same tool is
`sphere-jax train` or `python -m sphere_jax.cli.train`. `python train.py --help` lists its flags."""

from sphere_jax.cli import train

if __name__ == "__main__":
  train.main()
