"""Ablation: the paper's point-feature table, no image features.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/image_none.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.image_features = "none"
  c.workdir = "workdirs/ablations/image_none"
  return c
