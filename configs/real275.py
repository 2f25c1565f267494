"""SpherePose on REAL275, the paper's main setting (CAMERA25 + REAL275 train mixed 3:1).

Run:
  python train.py --config configs/real275.py --config.data.root=data/NOCS \
      --config.model.dinov2.checkpoint=weights/dinov2_vits14_pretrain.pth
  python evaluate.py --workdir workdirs/real275
"""

from sphere_jax.config import default_config


def get_config():
  c = default_config()
  c.workdir = "workdirs/real275"
  c.data.name = "real275"
  c.data.root = "data/NOCS"
  c.data.fill_holes = True  # REAL depth hole filling, as the predecessors do for REAL275
  c.data.mix_ratio = (3, 1)
  return c
