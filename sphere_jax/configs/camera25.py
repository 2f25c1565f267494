"""SpherePose on CAMERA25 (synthetic CAMERA training images only).

Every choice of this paper path, with the paper's words or the predecessor file it follows and
the switch that changes it, is tabled in docs/fidelity.md.

Run:
  python train.py --config configs/camera25.py --config.data.root=data/NOCS \
      --config.model.dinov2.checkpoint=weights/dinov2_vits14_pretrain.pth
  python evaluate.py --workdir workdirs/camera25
The t/s network as VI-Net trains it (the two-step recipe of configs/real275.py): first
`--config configs/camera25.py:stage=ts`, then the command above with
`--config.train.ts_from=workdirs/camera25-stage=ts`. `configs/camera25.py:plus`: this project's own
improvements (docs/decisions.md).

Test detections are the Mask R-CNN segmentation results of the NOCS / DPDN family (paper
§4.1), read from data/NOCS/segmentation_results/CAMERA25 (the folder VI-Net and AG-Pose read:
AG-Pose provider/nocs_dataset.py TestDataset; DPDN's own release has REAL275 files only).
--config.data.test_masks=gt scores ground-truth masks instead; its tables then say "GT masks".
"""

from sphere_jax.config import default_config, variants


def get_config(arg=None):
  """This config, with the named variants of `arg` (sphere_jax.config.variants) applied."""
  c = default_config()
  c.workdir = "workdirs/camera25"
  c.data.name = "camera25"
  c.data.root = "data/NOCS"
  # Composed depth (the default), hole-filled for training and for the CAMERA25 test images,
  # as AG-Pose provider/nocs_dataset.py (VI-Net reads the raw depth, unfilled, for CAMERA25).
  c.data.fill_holes_camera = True
  c.data.test_masks = "mrcnn"
  c.data.test_results = "CAMERA25"
  c.model.nocs_head = "per_class"  # DPDN model/modules.py, AG-Pose model/Net_modules.py
  return variants.apply(c, arg)
