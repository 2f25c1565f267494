"""The configuration schema: every field a run reads, with the paper's values as defaults.

`configs/*.py` files start from `default_config()` and override what they change, so one
place documents every switch (docs/decisions.md#the-model). Each paper ablation is one field
here; `variants.SWITCHES` names them for `--config FILE:name=value`. The defaults hold only the
paper's choices and, where it is silent, its predecessors' (every field cited in
docs/fidelity.md); the project's own improvements are the named variant `plus`
(`variants.plus`, `configs/real275.py:plus`).
"""

import ml_collections

# NOCS categories, 1-based class ids in the official files; models use 0-based ids.
NOCS_CATEGORIES = ("bottle", "bowl", "camera", "can", "laptop", "mug")
NOCS_SYMMETRIC = ("bottle", "bowl", "can")
HOUSECAT6D_CATEGORIES = (
  "box",
  "bottle",
  "can",
  "cup",
  "remote",
  "teapot",
  "cutlery",
  "glass",
  "shoe",
  "tube",
)
HOUSECAT6D_SYMMETRIC = ("bottle", "can", "glass")


def model_config() -> ml_collections.ConfigDict:
  """The rotation network and the translation/size network (paper config, L = 6)."""
  m = ml_collections.ConfigDict()
  m.num_classes = len(NOCS_CATEGORIES)
  m.dtype = "float32"  # compute dtype: float32 | bfloat16 (parameters stay float32)

  # Spherical grid (the paper's grid ablation table): healpix | equirectangular | super_fibonacci.
  m.grid = "healpix"
  m.nside = 8  # healpix: M = 12 * nside^2 = 768
  m.nest = False  # healpix pixel order; RING as healpy's default
  m.equirect_shape = (28, 28)  # equirectangular: latitude x longitude = 784 cells
  m.fibonacci_cells = 768  # super_fibonacci: M
  m.max_radius = 0.6  # VI-Net's eligibility cut-off in normalised units

  # Point features (the paper's point-backbone and point-feature ablation tables).
  m.use_rgb = True
  m.use_radius = True
  # colorpointnet2 | pointnet2 | hp_ppf (SecondPose's parameter-free point-pair features, the
  # row of the paper's point-feature ablation table) | none
  m.point_backbone = "colorpointnet2"
  # HP-PPF (SecondPose `model/VI_Net_geodino.py`): normals of `num_points` sampled points from
  # their `normal_neighbors` nearest neighbours, PPFs averaged over kNN rings ending at `rings`.
  m.ppf = ml_collections.ConfigDict()
  m.ppf.num_points = 300
  m.ppf.normal_neighbors = 10
  m.ppf.rings = (10, 20, 40, 80, 160, 300)
  m.image_features = "dinov2"  # dinov2 | resnet18 | none
  m.dinov2 = ml_collections.ConfigDict()
  m.dinov2.checkpoint = ""  # path to dinov2_vits14_pretrain.pth or HF model.safetensors
  # Training with image_features='dinov2' and no checkpoint refuses to start unless this is set
  # (tests and benchmarks): random ViT weights would silently stand in for the pretrained ones.
  m.dinov2.allow_random = False
  m.dinov2.depth = 12  # ViT-S/14 has 12 blocks; tests build shallower models
  m.dinov2.embed_dim = 384
  m.dinov2.num_heads = 6
  m.crop_size = 224

  # PointNet++ MSG (docs/conventions.md#pointnet), VI-Net's `PointNet2MSG` layer table
  # (model/module.py). The radii serve the ball-query groupings only: the rotation branch sees
  # points divided by the box diagonal (objects of ~0.2 m diagonal grow ~5x), so VI-Net's
  # metric radii (0.01..0.16 m, kept for the t/s net below) are scaled by 5 into normalised
  # units. The paper gives none (its grouping is kNN, below).
  m.pointnet2 = ml_collections.ConfigDict()
  m.pointnet2.npoints = (512, 256, 128, 64)
  m.pointnet2.radii = ((0.05, 0.1), (0.1, 0.2), (0.2, 0.4), (0.4, 0.8))
  m.pointnet2.nsamples = (16, 32)
  m.pointnet2.sa_mlps = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256))
  m.pointnet2.fp_mlps = ((256, 256), (256, 256), (256, 256), (512, 512))  # FP1..FP4
  # False: every point is eligible for FPS, VI-Net's kernel (lib/pointnet2/_ext_src/src/
  # sampling_gpu.cu has `// if (mag <= 1e-3) continue;` commented out), the kernel of the
  # layout ColorPointNet++ is (VI-Net's PointNet2MSG with dim_in=3, use_xyz=False: its 1,389,664
  # parameters). True: AG-Pose's and DPDN's kernel, which never picks a point with squared norm
  # <= 1e-3 after the first (model/pointnet2/_ext_src/src/sampling_gpu.cu).
  m.pointnet2.fps_skip_origin = False
  # Grouping (models/pointnet2.py): the paper's kNN ("the kNN operation employed in the grouping
  # and interpolation processes", method section and appendix; k = nsamples per scale) as
  # knn_dense (a top-k table, max over k: the fastest layout on CPU, docs/performance_knn.md)
  # | knn (the same neighbours as packed pairs pooled with segment ops, the same numbers)
  # | dense (ball query as the predecessors' CUDA kernel, an (S, k) padded table)
  # | segment (the same ball query as exact pairs with segment ops).
  m.pointnet2.grouping = "knn_dense"

  # Spherical Transformer encoder.
  m.width = 128  # C
  m.num_layers = 6  # L
  m.num_heads = 4
  m.mlp_ratio = 4
  m.attention = "softmax"  # softmax | chunked | linear
  m.attention_chunk = 512  # query chunk for the memory-efficient path
  m.attention_implementation = ""  # '' (XLA einsums) | xla | cudnn (jax.nn.dot_product_attention)
  # Initial value of the learnable (M, C) position embedding (the paper gives none):
  # trunc_normal (std 0.02, as the paper's own ViT initialises its learnable position embedding:
  # DINOv2 dinov2/models/vision_transformer.py init_weights) | anchor_fourier (this project's:
  # random Fourier features of the anchor directions, so neighbouring cells start alike and
  # empty cells learn from their neighbours sooner; the `plus` variant).
  m.pos_embed_init = "trunc_normal"
  # NOCS head: per_class (3 outputs per category, gathered by class id: DPDN
  # `model/modules.py`, AG-Pose `model/Net_modules.py`, which the paper follows for the NOCS
  # predictor; the paper configs set it) | shared (one head for all categories). The schema
  # default stays 'shared' because workdirs written before the field existed used it.
  m.nocs_head = "shared"
  # Add a learned class embedding to every cell token (this project's; the `plus` variant).
  m.class_embedding = False
  # Run the L encoder blocks as one `nnx.scan` over stacked parameters (one block compiled
  # once) rather than an unrolled Python loop (L copies in the compiled program). Off: on
  # XLA:CPU the scan compiled no faster and stepped slower with more temp memory
  # (benchmarks/bench.py, variant 'scan'; docs/performance.md). Parameter paths differ between
  # the two, so a workdir trains and restores with the layout it was written with.
  m.scan_layers = False

  # Translation/size network (VI-Net's PointNet++ in metres, features [xyz, rgb]).
  m.tsnet = ml_collections.ConfigDict()
  m.tsnet.npoints = (512, 256, 128, 64)
  m.tsnet.radii = ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16))
  m.tsnet.nsamples = (16, 32)
  m.tsnet.sa_mlps = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256))
  m.tsnet.fp_mlps = ((256, 256), (256, 256), (256, 256), (512, 512))
  m.tsnet.head_mlp = (256, 128)  # per-point translation / size heads' hidden widths
  m.tsnet.dropout = 0.2
  # VI-Net's kernel has the near-origin skip commented out (lib/pointnet2/_ext_src/src/
  # sampling_gpu.cu); on centred metric points it would exclude everything within 3.2 cm of
  # the centroid.
  m.tsnet.fps_skip_origin = False
  # Ball query as VI-Net's PN2 (model/PN2.py passes these metric radii to its PointNet2MSG):
  # dense | segment | knn | knn_dense, as model.pointnet2.grouping.
  m.tsnet.grouping = "dense"
  return m


def default_config() -> ml_collections.ConfigDict:
  """The paper's configuration (REAL275-style training); configs/*.py override it."""
  c = ml_collections.ConfigDict()
  c.seed = 1
  c.workdir = "workdirs/default"
  # Modules a fork's registered loss / grid / image backbone come from, imported by every
  # command before it reads the config (config/extensions.py); train.py records them itself.
  c.extensions = ()
  c.model = model_config()

  c.data = ml_collections.ConfigDict()
  c.data.name = "synthetic"  # synthetic | camera25 | real275 | housecat6d
  c.data.root = "data/synthetic"
  c.data.num_points = 2048
  c.data.num_workers = 2
  c.data.mix_ratio = (3, 1)  # CAMERA : REAL for real275 training
  c.data.records = ""  # per-instance record shards (sphere_jax.data.records); '' = decode PNGs
  c.data.fill_holes = False  # REAL depth hole filling (predecessors' fill_missing)
  # Train on the other images when label files cannot train (train.py --skip_bad_labels):
  # every bad one is listed in <workdir>/skipped_labels.txt. Off: they are all named, and
  # nothing trains.
  c.data.skip_bad_labels = False
  c.data.use_composed_depth = True  # CAMERA composed depth when present (train; CAMERA25 test)
  # fill_missing on CAMERA depth too (training images and the CAMERA25 test images), as
  # AG-Pose provider/nocs_dataset.py (every depth image it reads) and VI-Net provider/dataset.py
  # (every training image when training for REAL275); the paper configs turn it on.
  c.data.fill_holes_camera = False
  # The training draw: image (a random image, then a random instance in it: VI-Net, AG-Pose
  # provider/*dataset.py) | instance (every instance once per epoch).
  c.data.draw = "image"
  c.data.test_masks = "gt"  # gt | mrcnn (segmentation_results masks)
  # Folder of the test results_*.pkl under <root>/segmentation_results ('' = the dataset's
  # name: CAMERA25 / REAL275); real275 uses DPDN's 'test_trainedwithMask'.
  c.data.test_results = ""
  c.data.synthetic = ml_collections.ConfigDict()
  c.data.synthetic.num_train = 2000
  c.data.synthetic.num_test = 100
  c.data.synthetic.seed = 0
  c.data.synthetic.depth_noise = False
  # standard | hard (`python -m sphere_jax.cli.synthetic --difficulty`): the hard split adds
  # occluders, sensor-like depth and imperfect detection masks (synthetic/hard.py), and is
  # generated under its own root.
  c.data.synthetic.difficulty = "standard"

  # Augmentation (paper appendix; VI-Net).
  c.augment = ml_collections.ConfigDict()
  c.augment.rotation_deg = 20.0
  c.augment.translation = 0.02
  c.augment.scale = (0.8, 1.2)
  c.augment.point_jitter = 0.001
  # (brightness, contrast, saturation, hue): AG-Pose provider/nocs_dataset.py and
  # provider/housecat6d_dataset.py `transforms.ColorJitter(0.4, 0.4, 0.4, 0.3)`, the image path's
  # predecessor (VI-Net provider/dataset.py has (0.2, 0.2, 0.2, 0.05)).
  c.augment.color_jitter = (0.4, 0.4, 0.4, 0.3)
  # The t/s network's augmentation, VI-Net mode 'ts' (provider/dataset.py): per-object-axis
  # scale of points and size label (1, 1 turns it off), then a shift of the re-centred points
  # and of the translation label by U(+-ts_shift)^3 m (0 turns it off); drawn in the train step.
  c.augment.ts_scale = (0.8, 1.2)
  c.augment.ts_shift = 0.02
  # The predecessors' rgb_add_noise (utils/data_utils.py): all (every training image, AG-Pose
  # provider/nocs_dataset.py, the same group's code) | synthetic (CAMERA images only, VI-Net
  # provider/dataset.py) | none.
  c.augment.rgb_noise = "all"
  # Where the colour jitter and the image noise run: device (inside the jitted train step,
  # data/device_augment.py: batched on the accelerator, drawn from the step's key) | host (in
  # the data workers, NumPy/OpenCV, data/augment.py). The same ops and distributions; 'device'
  # takes rgb_noise all | none (the batch does not say which images are rendered).
  c.augment.image_ops = "device"
  # Rotate the label of a y-symmetric category (bottle, bowl, can) to the canonical member of
  # its equivalence class (data/augment.py canonicalize_symmetric), so one target exists per
  # view. The per-axis object scale of the t/s network is `ts_scale` above.
  c.augment.canonicalize = True

  c.loss = ml_collections.ConfigDict()
  c.loss.name = "hyperbolic_l2"  # l1 | smooth_l1 | hyperbolic_l1 | l2 | hyperbolic_l2
  c.loss.corr_weight = 1.0
  c.loss.t_weight = 1.0
  c.loss.s_weight = 1.0

  c.train = ml_collections.ConfigDict()
  c.train.batch_size = 64
  c.train.num_steps = 200_000
  c.train.learning_rate = 1e-3
  c.train.warmup_steps = 2000
  # Adam as VI-Net `config/base.yaml` (whose Adam + warm-up cosine, lr 1e-3, 200K iterations
  # the paper's appendix describes): betas (0.5, 0.999), eps 1e-6, weight decay 0 (torch's
  # coupled L2 form when non-zero).
  c.train.b1 = 0.5
  c.train.b2 = 0.999
  c.train.eps = 1e-6
  c.train.weight_decay = 0.0
  c.train.log_every = 100
  c.train.checkpoint_every = 5000
  c.train.keep_checkpoints = 3
  # Also write TensorBoard events into the workdir (`tensorboard --logdir workdirs`): the logged
  # scalars, the config as hyperparameters, the curves, and evaluate.py's metrics per evaluated
  # checkpoint (sphere_jax/io/tensorboard_events.py). metrics.jsonl is written either way.
  c.train.tensorboard = True
  # Which networks a run builds and trains: both (the rotation network, and the t/s network
  # unless `ts_from` names one) | ts (the t/s network alone: no rotation network, no DINOv2;
  # VI-Net trains it so, `train.py --mode ts`; the `stage=ts` variant, step 1 of the paper
  # configs' recipe).
  c.train.stage = "both"
  # Rotation-only training (train/shared_ts.py): '' trains both networks; a finished training
  # workdir (a `stage=ts` run, or any run with the same t/s network) gives this run its t/s
  # network, frozen (no t/s forward, loss or optimizer state): step 2 of the recipe.
  c.train.ts_from = ""

  c.eval = ml_collections.ConfigDict()
  c.eval.ransac_hypotheses = 128
  c.eval.ransac_sample_size = 5
  c.eval.batch_size = 32
  c.eval.split = "test"
  return c
