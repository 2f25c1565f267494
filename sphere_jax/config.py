"""The configuration schema: every field a run reads, with the paper's values as defaults.

`configs/*.py` files start from `default_config()` and override what they change, so one
place documents every switch (DESIGN.md §2). Each ablation of the paper is one field here.
"""

import importlib.util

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

  # Spherical grid (paper Table ablation_grid): healpix | equirectangular | super_fibonacci.
  m.grid = "healpix"
  m.nside = 8  # healpix: M = 12 * nside^2 = 768
  m.nest = False  # healpix pixel order; RING as healpy's default
  m.equirect_shape = (28, 28)  # equirectangular: latitude x longitude = 784 cells
  m.fibonacci_cells = 768  # super_fibonacci: M
  m.max_radius = 0.6  # VI-Net's eligibility cut-off in normalised units

  # Point features (paper Table ablation_feat_point / ablation_feat_detail).
  m.use_rgb = True
  m.use_radius = True
  m.point_backbone = "colorpointnet2"  # colorpointnet2 | pointnet2 | none
  m.image_features = "dinov2"  # dinov2 | resnet18 | none
  m.dinov2 = ml_collections.ConfigDict()
  m.dinov2.checkpoint = ""  # path to dinov2_vits14_pretrain.pth or HF model.safetensors
  m.dinov2.depth = 12  # ViT-S/14 has 12 blocks; tests build shallower models
  m.dinov2.embed_dim = 384
  m.dinov2.num_heads = 6
  m.crop_size = 224

  # PointNet++ MSG (DESIGN §2). The rotation branch sees points divided by the box diagonal
  # (objects of ~0.2 m diagonal grow ~5x), so VI-Net's metric radii (0.01..0.16 m, kept for
  # the t/s net below) are scaled by 5 into normalised units. The paper does not give them.
  m.pointnet2 = ml_collections.ConfigDict()
  m.pointnet2.npoints = (512, 256, 128, 64)
  m.pointnet2.radii = ((0.05, 0.1), (0.1, 0.2), (0.2, 0.4), (0.4, 0.8))
  m.pointnet2.nsamples = (16, 32)
  m.pointnet2.sa_mlps = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256))
  m.pointnet2.fp_mlps = ((256, 256), (256, 256), (256, 256), (512, 512))  # FP1..FP4

  # Spherical Transformer encoder.
  m.width = 128  # C
  m.num_layers = 6  # L
  m.num_heads = 4
  m.mlp_ratio = 4
  m.attention = "softmax"  # softmax | chunked | linear
  m.attention_chunk = 512  # query chunk for the memory-efficient path
  m.attention_implementation = ""  # '' (XLA) | cudnn, passed to jax.nn.dot_product_attention
  # Initial value of the learnable (M, C) position embedding (the paper leaves it open):
  # anchor_fourier (random Fourier features of the anchor directions: neighbouring cells start
  # alike, so empty cells learn from their neighbours sooner) | trunc_normal (ViT-style).
  m.pos_embed_init = "anchor_fourier"
  # NOCS head: shared (category-agnostic, the paper) | per_class (3 outputs per category).
  m.nocs_head = "shared"
  m.class_embedding = False  # add a learned class embedding to every cell token

  # Translation/size network (VI-Net's PointNet++ in metres, features [xyz, rgb]).
  m.tsnet = ml_collections.ConfigDict()
  m.tsnet.npoints = (512, 256, 128, 64)
  m.tsnet.radii = ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16))
  m.tsnet.nsamples = (16, 32)
  m.tsnet.sa_mlps = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256))
  m.tsnet.fp_mlps = ((256, 256), (256, 256), (256, 256), (512, 512))
  m.tsnet.head_mlp = (256, 128)  # per-point translation / size heads' hidden widths
  m.tsnet.dropout = 0.2
  return m


def default_config() -> ml_collections.ConfigDict:
  """The paper's configuration (REAL275-style training); configs/*.py override it."""
  c = ml_collections.ConfigDict()
  c.seed = 1
  c.workdir = "workdirs/default"
  c.model = model_config()

  c.data = ml_collections.ConfigDict()
  c.data.name = "synthetic"  # synthetic | camera25 | real275 | housecat6d
  c.data.root = "data/synthetic"
  c.data.num_points = 2048
  c.data.num_workers = 2
  c.data.mix_ratio = (3, 1)  # CAMERA : REAL for real275 training
  c.data.records = ""  # per-instance record shards (sphere_jax.data.records); '' = decode PNGs
  c.data.fill_holes = False  # REAL depth hole filling (predecessors' fill_missing)
  c.data.use_composed_depth = True  # CAMERA composed depth when present
  c.data.test_masks = "gt"  # gt | mrcnn (segmentation_results masks)
  c.data.synthetic = ml_collections.ConfigDict()
  c.data.synthetic.num_train = 2000
  c.data.synthetic.num_test = 100
  c.data.synthetic.seed = 0
  c.data.synthetic.depth_noise = False

  # Augmentation (paper appendix; VI-Net).
  c.augment = ml_collections.ConfigDict()
  c.augment.rotation_deg = 20.0
  c.augment.translation = 0.02
  c.augment.scale = (0.8, 1.2)
  c.augment.point_jitter = 0.001
  c.augment.color_jitter = (0.2, 0.2, 0.2, 0.05)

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
  c.train.b1 = 0.9
  c.train.b2 = 0.999
  c.train.log_every = 100
  c.train.checkpoint_every = 5000
  c.train.keep_checkpoints = 3

  c.eval = ml_collections.ConfigDict()
  c.eval.ransac_hypotheses = 128
  c.eval.ransac_sample_size = 5
  c.eval.batch_size = 32
  c.eval.split = "test"
  return c


def load_config_file(path: str) -> ml_collections.ConfigDict:
  """`get_config()` of a config file (as `--config` takes), for tools outside absl flags."""
  spec = importlib.util.spec_from_file_location("_sphere_jax_config_file", path)
  if spec is None or spec.loader is None:
    raise FileNotFoundError(f"config file {path!r}: not a Python file")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()
