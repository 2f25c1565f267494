"""Ablation: the paper's point-feature table, without the RGB point feature.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/no_rgb.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.use_rgb = False
  c.workdir = "workdirs/ablations/no_rgb"
  return c
