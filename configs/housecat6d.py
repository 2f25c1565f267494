"""SpherePose on HouseCat6D (ten household categories; bottle, can, glass y-symmetric).

Run:
  python train.py --config configs/housecat6d.py --config.data.root=data/HouseCat6D \
      --config.model.dinov2.checkpoint=weights/dinov2_vits14_pretrain.pth
  python evaluate.py --workdir workdirs/housecat6d
"""

from sphere_jax.config import HOUSECAT6D_CATEGORIES, default_config


def get_config():
  c = default_config()
  c.workdir = "workdirs/housecat6d"
  c.data.name = "housecat6d"
  c.data.root = "data/HouseCat6D"
  c.data.fill_holes = True
  c.model.num_classes = len(HOUSECAT6D_CATEGORIES)
  return c
