"""Ablation: image-feature ablation, a trainable ResNet18 instead of DINOv2.

One switch on top of the REAL275 config.

Run:
  python train.py --config configs/ablations/image_resnet18.py --config.data.root=data/NOCS
"""

from configs.real275 import get_config as base_config


def get_config():
  c = base_config()
  c.model.image_features = "resnet18"
  c.workdir = "workdirs/ablations/image_resnet18"
  return c
