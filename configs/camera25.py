"""SpherePose on CAMERA25 (synthetic CAMERA training images only).

Run:
  python train.py --config configs/camera25.py --config.data.root=data/NOCS \
      --config.model.dinov2.checkpoint=weights/dinov2_vits14_pretrain.pth
  python evaluate.py --workdir workdirs/camera25
"""

from sphere_jax.config import default_config


def get_config():
  c = default_config()
  c.workdir = "workdirs/camera25"
  c.data.name = "camera25"
  c.data.root = "data/NOCS"
  return c
