"""Ablation: the paper's point-backbone table, no point backbone.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/backbone_none.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.point_backbone = "none"
  c.workdir = "workdirs/ablations/backbone_none"
  return c
