"""The CPU default: the built-in synthetic dataset and a model sized for a 2-core machine.

Run (what `python train.py` with no arguments does, then the evaluation):
  python train.py --config configs/synthetic.py
  python evaluate.py --workdir workdirs/synthetic

Differences from the paper config (configs/real275.py), all for CPU time: fewer points and
cells (N = 512, nside 4 -> M = 192), a narrower 2-layer encoder, no ColorPointNet++ (its
quarter-width table is kept for `--config.model.point_backbone=colorpointnet2`), a
quarter-width t/s net with quarter-width heads, and no DINOv2 (random ViT weights carry no
information, and no pretrained weights ship with the project). Training samples come from
record shards written once after generation, so no PNG is decoded per step.

Without DINOv2 a cell knows only its point's colour and radius, nothing of which category or
part it shows, so the rotation network is told the category: a per-class NOCS head
(`model.nocs_head`, 3 outputs per category as AG-Pose / DPDN) and a class embedding added to
every cell token (`model.class_embedding`); each of these, the anchor-Fourier position
embedding and the learning rate of 2e-3 measured better than the paper's choice at this size
(README "Results" holds the numbers). 4 encoder layers or ColorPointNet++ were no better in
the same training time.

Variants: `--config configs/synthetic.py:loss=l2` (the switches of docs/ablations.md), and
`:size=tiny` (the tests' seconds-long setup).
"""

from sphere_jax.config import default_config, variants

SMALL_SA = ((8, 8, 16), (16, 16, 32), (32, 32, 64), (64, 64, 128))
SMALL_FP = ((64, 64), (64, 64), (64, 64), (128, 128))


def get_config(arg=None):
  """This config, with the named variants of `arg` (sphere_jax.config.variants) applied."""
  c = default_config()
  c.workdir = "workdirs/synthetic"
  c.data.name = "synthetic"
  c.data.root = "data/synthetic"
  c.data.records = "data/synthetic_records"
  c.data.num_points = 512
  c.data.synthetic.num_train = 1200
  c.data.synthetic.num_test = 100

  m = c.model
  m.nside = 4
  m.image_features = "none"
  # ColorPointNet++ costs ~60% of a CPU step even at quarter width; the paper's ablation
  # (point-backbone table) loses 2.3 points of 5deg2cm without it.
  m.point_backbone = "none"
  m.nocs_head = "per_class"
  m.class_embedding = True
  # The CPU recipe's own choices, pinned where the paper configs' defaults differ (they hold the
  # paper's: docs/fidelity.md): the anchor-Fourier start, and for the ColorPointNet++ ablation
  # rows AG-Pose's FPS near-origin skip with ball-query grouping, as this recipe was measured.
  m.pos_embed_init = "anchor_fourier"
  m.pointnet2.fps_skip_origin = True
  m.pointnet2.grouping = "dense"
  m.width = 64
  m.num_layers = 2
  m.num_heads = 4
  for net in (m.pointnet2, m.tsnet):
    net.npoints = (128, 64, 32, 16)
    net.nsamples = (8, 16)
    net.sa_mlps = SMALL_SA
    net.fp_mlps = SMALL_FP
  m.tsnet.head_mlp = (64, 32)

  # Without image features the crop only feeds nothing but the pixel remap: keep it tiny, and
  # skip colour jitter (half the CPU cost of a training sample).
  m.crop_size = 32
  c.augment.color_jitter = (0.0, 0.0, 0.0, 0.0)
  c.augment.rgb_noise = "none"  # image noise: the same reasoning as the colour jitter

  t = c.train
  t.batch_size = 16
  t.num_steps = 3600
  t.learning_rate = 2e-3
  # The CPU recipe was tuned with optax's Adam defaults, not the paper configs' VI-Net settings
  # (b1 0.5, eps 1e-6, docs/fidelity.md): a short run at 2e-3 wants the usual momentum.
  t.b1 = 0.9
  t.eps = 1e-8
  t.warmup_steps = 200
  t.log_every = 50
  t.checkpoint_every = 500
  c.eval.batch_size = 16
  return variants.apply(c, arg)
