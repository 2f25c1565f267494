"""Ablation: the paper's point-feature table, HP-PPF instead of ColorPointNet++.

HP-PPF (SecondPose): normals of 300 points sampled from the 2048, point-pair features averaged
over six nearest-neighbour rings, interpolated to every point (sphere_jax/geometry/ppf.py).
One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/backbone_hp_ppf.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.point_backbone = "hp_ppf"
  c.workdir = "workdirs/ablations/backbone_hp_ppf"
  return c
