"""Ablation: the paper's spherical-grid table, Super-Fibonacci spirals, M = 768.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/grid_super_fibonacci.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.grid = "super_fibonacci"
  c.workdir = "workdirs/ablations/grid_super_fibonacci"
  return c
