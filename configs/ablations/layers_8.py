"""Ablation: the paper's encoder-depth table, L = 8.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/layers_8.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.num_layers = 8
  c.workdir = "workdirs/ablations/layers_8"
  return c
