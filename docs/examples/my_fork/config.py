"""The fork's experiment: the CPU default with the fork's loss, grid and image backbone."""

import my_fork.losses  # noqa: F401  (registers "squared_l2"; train.py records the module)
from sphere_jax.configs import synthetic


def get_config(arg=None):
  """configs/synthetic.py with `arg`'s variants (`:size=tiny`), then the fork's three pieces."""
  c = synthetic.get_config(arg)
  c.workdir = "workdirs/my_fork"
  c.extensions = ("my_fork.grids", "my_fork.backbones")  # every command imports these first
  c.loss.name = "squared_l2"
  c.model.grid = "icosahedron"
  c.model.image_features = "patch_conv"
  return c
