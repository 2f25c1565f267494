"""Ablation: the paper's spherical-grid table, Equirectangular 28 x 28 = 784 cells.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/grid_equirectangular.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.grid = "equirectangular"
  c.workdir = "workdirs/ablations/grid_equirectangular"
  return c
