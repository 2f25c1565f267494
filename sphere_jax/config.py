"""The configuration schema: every field a run reads, with the paper's values as defaults.

`configs/*.py` files start from `default_config()` and override what they change, so one
place documents every switch (docs/decisions.md#the-model). Each paper ablation is one field here.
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

  # PointNet++ MSG (docs/conventions.md#pointnet). The rotation branch sees points divided by
  # the box diagonal (objects of ~0.2 m diagonal grow ~5x), so VI-Net's metric radii
  # (0.01..0.16 m, kept for the t/s net below) are scaled by 5 into normalised units. The paper
  # does not give them.
  m.pointnet2 = ml_collections.ConfigDict()
  m.pointnet2.npoints = (512, 256, 128, 64)
  m.pointnet2.radii = ((0.05, 0.1), (0.1, 0.2), (0.2, 0.4), (0.4, 0.8))
  m.pointnet2.nsamples = (16, 32)
  m.pointnet2.sa_mlps = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256))
  m.pointnet2.fp_mlps = ((256, 256), (256, 256), (256, 256), (512, 512))  # FP1..FP4
  # FPS never picks a point with squared norm <= 1e-3 (after the first): AG-Pose's and DPDN's
  # pointnet2 kernel `if (mag <= 1e-3) continue;` (model/pointnet2/_ext_src/src/sampling_gpu.cu),
  # the code family ColorPointNet++ comes from. False: every point is eligible (VI-Net's kernel).
  m.pointnet2.fps_skip_origin = True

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
  # NOCS head: per_class (3 outputs per category, gathered by class id: DPDN
  # `model/modules.py`, AG-Pose `model/Net_modules.py`, which the paper follows for the NOCS
  # predictor; the paper configs set it) | shared (one head for all categories). The schema
  # default stays 'shared' because workdirs written before the field existed used it.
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
  # VI-Net's kernel has the near-origin skip commented out (lib/pointnet2/_ext_src/src/
  # sampling_gpu.cu); on centred metric points it would exclude everything within 3.2 cm of
  # the centroid.
  m.tsnet.fps_skip_origin = False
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

  # Augmentation (paper appendix; VI-Net).
  c.augment = ml_collections.ConfigDict()
  c.augment.rotation_deg = 20.0
  c.augment.translation = 0.02
  c.augment.scale = (0.8, 1.2)
  c.augment.point_jitter = 0.001
  c.augment.color_jitter = (0.2, 0.2, 0.2, 0.05)
  # The t/s network's augmentation, VI-Net mode 'ts' (provider/dataset.py): per-object-axis
  # scale of points and size label (1, 1 turns it off), then a shift of the re-centred points
  # and of the translation label by U(+-ts_shift)^3 m (0 turns it off); drawn in the train step.
  c.augment.ts_scale = (0.8, 1.2)
  c.augment.ts_shift = 0.02
  # The predecessors' rgb_add_noise (utils/data_utils.py): all (every training image, AG-Pose
  # provider/nocs_dataset.py, the same group's code) | synthetic (CAMERA images only, VI-Net
  # provider/dataset.py) | none.
  c.augment.rgb_noise = "all"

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


# ---------------------------------------------------------------------------------------------
# Validation: every value a run reads, checked before any work (data, workdir, compile).

# The string choices of the schema. The model modules hold the same tuples (attention.NAMES,
# grids.GRID_NAMES, image_features.BACKBONES, encoder.POS_EMBED_INITS; tests/test_config.py
# keeps them equal); they are repeated here so checking a config imports no JAX model code.
CHOICES = {
  "model.dtype": ("float32", "bfloat16"),
  "model.grid": ("healpix", "equirectangular", "super_fibonacci"),
  "model.point_backbone": ("colorpointnet2", "pointnet2", "hp_ppf", "none"),
  "model.image_features": ("dinov2", "resnet18", "none"),
  "model.attention": ("softmax", "chunked", "linear"),
  "model.attention_implementation": ("", "xla", "cudnn"),  # jax.nn.dot_product_attention's
  "model.pos_embed_init": ("anchor_fourier", "trunc_normal"),
  "model.nocs_head": ("shared", "per_class"),
  "data.name": ("synthetic", "camera25", "real275", "housecat6d"),
  "data.test_masks": ("gt", "mrcnn"),
  "data.draw": ("image", "instance"),  # data.pipeline.DRAW_MODES
  "augment.rgb_noise": ("all", "synthetic", "none"),  # data.augment.RGB_NOISE_MODES
}
_POSITIVE_INTS = (
  "model.num_classes model.nside model.fibonacci_cells model.crop_size model.width "
  "model.num_heads model.mlp_ratio model.attention_chunk model.dinov2.depth "
  "model.dinov2.embed_dim model.dinov2.num_heads data.num_points data.synthetic.num_train "
  "train.batch_size train.num_steps train.log_every train.checkpoint_every "
  "train.keep_checkpoints eval.ransac_hypotheses eval.batch_size"
).split()
_NON_NEGATIVE_INTS = "seed data.num_workers data.synthetic.num_test data.synthetic.seed".split()
_NON_NEGATIVE_INTS += ["train.warmup_steps", "model.num_layers"]  # 0 layers: an ablation
_POSITIVE_NUMBERS = "model.max_radius train.learning_rate".split()
_NON_NEGATIVE_NUMBERS = (
  "augment.rotation_deg augment.translation augment.point_jitter loss.corr_weight "
  "loss.t_weight loss.s_weight"
).split()
_BOOLS = (
  "model.nest model.use_rgb model.use_radius model.class_embedding data.fill_holes "
  "data.use_composed_depth data.synthetic.depth_noise data.fill_holes_camera "
  "model.pointnet2.fps_skip_origin model.tsnet.fps_skip_origin"
).split()
_STRINGS = "workdir data.root data.records model.dinov2.checkpoint".split()
# Paper-path fields (evaluation masks, DINOv2 switch, Adam, HP-PPF): docs/fidelity.md.
_POSITIVE_INTS += ["model.ppf.num_points", "model.ppf.normal_neighbors"]
_POSITIVE_NUMBERS += ["train.eps"]
_NON_NEGATIVE_NUMBERS += ["train.weight_decay"]
_BOOLS += ["model.dinov2.allow_random"]
_STRINGS += ["data.test_results"]




def _grid_names() -> tuple[str, ...]:
  from sphere_jax.geometry import grids

  return grids.names()


def _image_backbone_names() -> tuple[str, ...]:
  from sphere_jax.models import image_features

  return image_features.backbone_names()


# Choices that research forks extend through a registry (`grids.register`,
# `image_features.register_image_backbone`): a name outside CHOICES is looked up there, so only a
# fork's name imports the model code.
_REGISTRIES = {"model.grid": _grid_names, "model.image_features": _image_backbone_names}


class ConfigError(ValueError):
  """A config value that no run can use; the message names each bad key path."""


_MISSING = object()


def _get(config, path: str):
  node = config
  for key in path.split("."):
    try:
      node = node[key]
    except (KeyError, TypeError, AttributeError):
      return _MISSING
  return node


def _is_int(v) -> bool:
  return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
  return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v  # v == v: not NaN


def _int_tuple(v, *, length=None, positive=True) -> bool:
  if not isinstance(v, (tuple, list)) or (length is not None and len(v) != length):
    return False
  return all(_is_int(x) and (x > 0 if positive else x >= 0) for x in v)


def config_problems(config) -> list[str]:
  """Every problem of `config`, one line each as 'key.path=value: what is expected'.

  Keys this schema does not know are not checked (forks and newer fields pass through); a
  known key that is absent is skipped (older workdir configs are read with defaults laid under).
  """
  problems = []

  def check(path, ok, expected):
    value = _get(config, path)
    if value is not _MISSING and not ok(value):
      problems.append(f"{path}={value!r}: expected {expected}")

  for path, choices in CHOICES.items():
    if path in _REGISTRIES:
      continue
    check(path, lambda v, c=choices: isinstance(v, str) and v in c, "one of " + "|".join(choices))
  for path, registry_names in _REGISTRIES.items():
    value = _get(config, path)
    if value is _MISSING or (isinstance(value, str) and value in CHOICES[path]):
      continue  # a built-in name: no registry import needed
    known = registry_names()  # a fork's registered grid or backbone counts
    if not (isinstance(value, str) and value in known):
      problems.append(f"{path}={value!r}: expected one of {'|'.join(known)}")
  loss = _get(config, "loss.name")
  if loss is not _MISSING:
    from sphere_jax import losses  # the registry: a fork's @losses.register names count

    if loss not in losses.names():
      problems.append(f"loss.name={loss!r}: expected one of {'|'.join(losses.names())}")
  for path in _POSITIVE_INTS:
    check(path, lambda v: _is_int(v) and v > 0, "a positive integer")
  for path in _NON_NEGATIVE_INTS:
    check(path, lambda v: _is_int(v) and v >= 0, "an integer >= 0")
  for path in _POSITIVE_NUMBERS:
    check(path, lambda v: _is_number(v) and v > 0, "a number > 0")
  for path in _NON_NEGATIVE_NUMBERS:
    check(path, lambda v: _is_number(v) and v >= 0, "a number >= 0")
  for path in _BOOLS:
    check(path, lambda v: isinstance(v, bool), "True or False")
  for path in _STRINGS:
    check(path, lambda v: isinstance(v, str), "a string")
  for path in ("train.b1", "train.b2"):
    check(path, lambda v: _is_number(v) and 0 <= v < 1, "a number in [0, 1)")
  check("model.tsnet.dropout", lambda v: _is_number(v) and 0 <= v < 1, "a number in [0, 1)")
  check("model.equirect_shape", lambda v: _int_tuple(v, length=2), "2 positive integers")
  check("data.mix_ratio", lambda v: _int_tuple(v, length=2, positive=False) and sum(v) > 0,
        "2 integers >= 0, not both 0")  # fmt: skip
  check("augment.scale", lambda v: isinstance(v, (tuple, list)) and len(v) == 2
        and all(_is_number(x) for x in v) and 0 < v[0] <= v[1],
        "(low, high) with 0 < low <= high")  # fmt: skip
  check("augment.ts_scale", lambda v: isinstance(v, (tuple, list)) and len(v) == 2
        and all(_is_number(x) for x in v) and 0 < v[0] <= v[1],
        "(low, high) with 0 < low <= high")  # fmt: skip
  check("augment.ts_shift", lambda v: _is_number(v) and v >= 0, "a number >= 0 (metres)")
  check("augment.color_jitter", lambda v: isinstance(v, (tuple, list)) and len(v) == 4
        and all(_is_number(x) and x >= 0 for x in v), "4 numbers >= 0")  # fmt: skip
  # Umeyama needs 3 non-collinear points per hypothesis.
  check("eval.ransac_sample_size", lambda v: _is_int(v) and v >= 3, "an integer >= 3")
  check("model.tsnet.head_mlp", lambda v: _int_tuple(v, length=2), "2 positive integers")
  for net in ("model.pointnet2", "model.tsnet"):
    problems += _pointnet_problems(config, net)
  width, heads = _get(config, "model.width"), _get(config, "model.num_heads")
  if _is_int(width) and _is_int(heads) and heads > 0 and width % heads:
    problems.append(f"model.width={width}: expected a multiple of model.num_heads={heads}")
  return problems


def _pointnet_problems(config, net: str) -> list[str]:
  """The PointNet++ tables: one entry per level, one radius per grouping scale."""
  npoints, radii, nsamples, sa, fp = (
    _get(config, f"{net}.{k}") for k in ("npoints", "radii", "nsamples", "sa_mlps", "fp_mlps")
  )
  if _MISSING in (npoints, radii, nsamples, sa, fp):
    return []
  problems = []
  if not _int_tuple(npoints) or not npoints:
    return [f"{net}.npoints={npoints!r}: expected a non-empty tuple of positive integers"]
  if not _int_tuple(nsamples) or not nsamples:
    problems.append(f"{net}.nsamples={nsamples!r}: expected a tuple of positive integers")
  levels = len(npoints)
  for key, table in (("radii", radii), ("sa_mlps", sa), ("fp_mlps", fp)):
    if not isinstance(table, (tuple, list)) or len(table) != levels:
      problems.append(f"{net}.{key}={table!r}: expected {levels} entries, one per npoints level")
    elif key != "radii" and not all(_int_tuple(row) and row for row in table):
      problems.append(f"{net}.{key}={table!r}: expected tuples of positive integers")
  shaped = isinstance(radii, (tuple, list)) and len(radii) == levels
  if shaped and isinstance(nsamples, (tuple, list)):
    for row in radii:
      ok = isinstance(row, (tuple, list)) and len(row) == len(nsamples)
      if not ok or not all(_is_number(r) and r > 0 for r in row):
        problems.append(
          f"{net}.radii={radii!r}: expected {len(nsamples)} positive radii per level "
          f"(one per {net}.nsamples entry)"
        )
        break
  return problems


def validate(config) -> None:
  """Raises one ConfigError listing every bad value of `config` (see `config_problems`)."""
  problems = config_problems(config)
  if problems:
    more = "".join(f"\n  {p}" for p in problems[1:])
    raise ConfigError(f"bad config: {problems[0]}{more}")
