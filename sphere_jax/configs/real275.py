"""SpherePose on REAL275, the paper's main setting (CAMERA25 + REAL275 train mixed 3:1).

Every choice of this paper path, with the paper's words or the predecessor file it follows and
the switch that changes it, is tabled in docs/fidelity.md.

Run, as VI-Net trains its two networks (docs/fidelity.md, Training): the t/s network alone
(no rotation network, no DINOv2; VI-Net's batch 128), then the rotation network on it, frozen:
  python train.py --config configs/real275.py:stage=ts --config.data.root=data/NOCS
  python train.py --config configs/real275.py --config.data.root=data/NOCS \
      --config.model.dinov2.checkpoint=weights/dinov2_vits14_pretrain.pth \
      --config.train.ts_from=workdirs/real275-stage=ts
  python evaluate.py --workdir workdirs/real275
Without --config.train.ts_from the second command trains both networks jointly (batch 64).

This project's own improvements over the paper are the variant `configs/real275.py:plus`
(docs/decisions.md, "The plus variant").

Each ablation of the paper is one named switch away (docs/ablations.md lists them), e.g. the
L2 loss row, trained into workdirs/real275-loss=l2:
  python train.py --config configs/real275.py:loss=l2 --config.data.root=data/NOCS

Test detections are DPDN's Mask R-CNN segmentation results (paper §4.1: "the same instance
segmentation masks as DPDN"), read from data/NOCS/segmentation_results/test_trainedwithMask
(DPDN's folder name; AG-Pose's download names the same files REAL275:
--config.data.test_results=REAL275). --config.data.test_masks=gt scores ground-truth masks
instead; its tables then say "GT masks".
"""

from sphere_jax.config import default_config, variants


def get_config(arg=None):
  """This config, with the named variants of `arg` (sphere_jax.config.variants) applied."""
  c = default_config()
  c.workdir = "workdirs/real275"
  c.data.name = "real275"
  c.data.root = "data/NOCS"
  c.data.fill_holes = True  # REAL depth hole filling, as the predecessors do for REAL275
  # CAMERA training depth filled too (AG-Pose provider/nocs_dataset.py, VI-Net
  # provider/dataset.py when training for REAL275: composed depth, then fill_missing).
  c.data.fill_holes_camera = True
  c.data.mix_ratio = (3, 1)
  c.data.test_masks = "mrcnn"
  c.data.test_results = "test_trainedwithMask"  # Self-DPDN provider/dataset.py TestDataset
  # Per-category NOCS head picked by class id (DPDN model/modules.py, AG-Pose
  # model/Net_modules.py), the NOCS predictor the paper says it follows (§3.2).
  c.model.nocs_head = "per_class"
  return variants.apply(c, arg)
