"""Ablation: the paper's encoder-depth table, L = 2.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/layers_2.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.num_layers = 2
  c.workdir = "workdirs/ablations/layers_2"
  return c
