"""The CPU default: the built-in synthetic dataset and a model sized for a 2-core machine.

Run (what `python train.py` with no arguments does, then the evaluation):
  python train.py --config configs/synthetic.py
  python evaluate.py --workdir workdirs/synthetic

Differences from the paper config (configs/real275.py), all for CPU time: fewer points and
cells (N = 1024, nside 4 -> M = 192), a narrower 2-layer encoder, a smaller ColorPointNet++
table and no DINOv2 (random ViT weights carry no information and no pretrained weights ship
with the project).
"""

from sphere_jax.config import default_config


def get_config():
  c = default_config()
  c.workdir = "workdirs/synthetic"
  c.data.name = "synthetic"
  c.data.root = "data/synthetic"
  c.data.num_points = 1024
  c.data.synthetic.num_train = 1200
  c.data.synthetic.num_test = 100

  m = c.model
  m.nside = 4
  m.image_features = "none"
  m.width = 64
  m.num_layers = 2
  m.num_heads = 4
  m.pointnet2.npoints = (256, 128, 64, 32)
  m.pointnet2.nsamples = (8, 16)

  t = c.train
  t.batch_size = 16
  t.num_steps = 3000
  t.warmup_steps = 200
  t.log_every = 50
  t.checkpoint_every = 500
  c.eval.batch_size = 16
  return c
