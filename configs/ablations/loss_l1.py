"""Ablation: the paper's loss table, L1.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/loss_l1.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.loss.name = "l1"
  c.workdir = "workdirs/ablations/loss_l1"
  return c
