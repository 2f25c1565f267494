"""Ablation: the paper's point-backbone table, PointNet++ (use_xyz) instead of ColorPointNet++.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/backbone_pointnet2.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.point_backbone = "pointnet2"
  c.workdir = "workdirs/ablations/backbone_pointnet2"
  return c
