"""SpherePose on HouseCat6D (ten household categories; bottle, can, glass y-symmetric).

Every choice of this paper path, with the paper's words or the predecessor file it follows and
the switch that changes it, is tabled in docs/fidelity.md.

Run:
  python train.py --config configs/housecat6d.py --config.data.root=data/HouseCat6D \
      --config.model.dinov2.checkpoint=weights/dinov2_vits14_pretrain.pth
  python evaluate.py --workdir workdirs/housecat6d
The t/s network as VI-Net trains it (the two-step recipe of configs/real275.py): first
`--config configs/housecat6d.py:stage=ts`, then the command above with
`--config.train.ts_from=workdirs/housecat6d-stage=ts`. `configs/housecat6d.py:plus`: this project's own
improvements (docs/decisions.md).

Test detections are the ground-truth instance masks (`instance/` images, score 1), as
AG-Pose's HouseCat6D test loader (provider/housecat6d_dataset.py TestDataset) and the
HouseCat6D toolbox's VI-Net port use: no Mask R-CNN results exist for HouseCat6D in the
predecessors, so the paper's HouseCat6D rows are GT-mask rows and so are ours.
"""

from sphere_jax.config import HOUSECAT6D_CATEGORIES, default_config, variants


def get_config(arg=None):
  """This config, with the named variants of `arg` (sphere_jax.config.variants) applied."""
  c = default_config()
  c.workdir = "workdirs/housecat6d"
  c.data.name = "housecat6d"
  c.data.root = "data/HouseCat6D"
  c.data.fill_holes = True
  c.data.test_masks = "gt"
  c.model.num_classes = len(HOUSECAT6D_CATEGORIES)
  c.model.nocs_head = "per_class"  # DPDN model/modules.py, AG-Pose model/Net_modules.py
  return variants.apply(c, arg)
