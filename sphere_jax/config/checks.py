"""Validation: every value a run reads, checked before any work (data, workdir, compile).

`config_problems` lists every bad value of a config; `validate` raises them as one
`ConfigError`. Loading a config (`files.load_config_file`, `files.read_config`) validates it.
"""

# The string choices of the schema. The model modules hold the same tuples (attention.NAMES,
# grids.GRID_NAMES, image_features.BACKBONES, encoder.POS_EMBED_INITS; tests/test_config.py
# keeps them equal); they are repeated here so checking a config imports no JAX model code.
CHOICES = {
  "model.dtype": ("float32", "bfloat16"),
  "model.grid": ("healpix", "equirectangular", "super_fibonacci"),
  "loss.name": ("l1", "smooth_l1", "hyperbolic_l1", "l2", "hyperbolic_l2"),  # losses.py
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
  "augment.image_ops": ("device", "host"),  # data.augment.IMAGE_OPS, data.device_augment
  # models.pointnet2 grouping; data.synthetic.hard.DIFFICULTIES
  "model.pointnet2.grouping": ("dense", "segment", "knn", "knn_dense"),
  "model.tsnet.grouping": ("dense", "segment", "knn", "knn_dense"),
  "train.stage": ("both", "ts"),  # train.state.STAGES
  "data.synthetic.difficulty": ("standard", "hard"),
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
  "model.pointnet2.fps_skip_origin model.tsnet.fps_skip_origin model.scan_layers "
  "augment.canonicalize"
).split()
_STRINGS = "workdir data.root data.records model.dinov2.checkpoint".split()
# Paper-path fields (evaluation masks, DINOv2 switch, Adam, HP-PPF): docs/fidelity.md.
_POSITIVE_INTS += ["model.ppf.num_points", "model.ppf.normal_neighbors"]
_POSITIVE_NUMBERS += ["train.eps"]
_NON_NEGATIVE_NUMBERS += ["train.weight_decay"]
_BOOLS += ["model.dinov2.allow_random"]
_STRINGS += ["data.test_results", "train.ts_from"]


# Choices that research forks extend through a registry (`losses.register`, `grids.register`,
# `image_features.register_image_backbone`): config_problems asks only for a non-empty string;
# a name outside CHOICES is checked against the registry where a command uses it
# (extensions.check_registered), after the workdir's extension modules are imported, so
# checking a config imports no model code and inference never asks for the loss.
REGISTRY_FIELDS = ("loss.name", "model.grid", "model.image_features")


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
    if path in REGISTRY_FIELDS:
      check(path, lambda v: isinstance(v, str) and bool(v), "a name (" + "|".join(choices) + ")")
    else:
      check(path, lambda v, c=choices: isinstance(v, str) and v in c, "one of " + "|".join(choices))
  check("extensions", lambda v: isinstance(v, (tuple, list)) and all(isinstance(n, str) for n in v),
        "a tuple of module names")  # fmt: skip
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
  if _get(config, "augment.image_ops") == "device" and _get(config, "augment.rgb_noise") == (
    "synthetic"
  ):
    problems.append(
      "augment.rgb_noise='synthetic': the device image ops (augment.image_ops='device') add "
      "the noise to every image or to none; use rgb_noise='all' (every training image "
      "rendered), 'none', or augment.image_ops='host'"
    )
  # Umeyama needs 3 non-collinear points per hypothesis.
  check("eval.ransac_sample_size", lambda v: _is_int(v) and v >= 3, "an integer >= 3")
  check("model.tsnet.head_mlp", lambda v: _int_tuple(v, length=2), "2 positive integers")
  for net in ("model.pointnet2", "model.tsnet"):
    problems += _pointnet_problems(config, net)
    problems += _knn_problems(config, net)
  if _get(config, "train.stage") == "ts" and _get(config, "train.ts_from") not in ("", _MISSING):
    problems.append(
      f"train.ts_from={_get(config, 'train.ts_from')!r}: expected '' with train.stage='ts' (a "
      "t/s-only run trains the t/s network; ts_from gives a rotation run a trained one)"
    )
  # The hard split corrupts depth its own way (synthetic/hard.py).
  if (
    _get(config, "data.synthetic.difficulty") == "hard"
    and _get(config, "data.synthetic.depth_noise") is True
  ):
    problems.append(
      "data.synthetic.depth_noise=True: expected False with data.synthetic.difficulty='hard' "
      "(the hard split has its own depth corruption)"
    )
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


_KNN = ("knn", "knn_dense")


def _knn_problems(config, net: str) -> list[str]:
  """kNN grouping takes k = nsamples[j] of every level's input points (no padding exists)."""
  grouping, npoints, nsamples = (_get(config, f"{net}.{k}") for k in ("grouping", "npoints",
                                                                      "nsamples"))  # fmt: skip
  num_points = _get(config, "data.num_points")
  if grouping not in _KNN or not (_int_tuple(npoints) and npoints and _int_tuple(nsamples)):
    return []
  if not nsamples or not (_is_int(num_points) and num_points > 0):
    return []  # (a bad data.num_points is its own problem)
  inputs = (num_points, *npoints[:-1])  # the points each level groups from
  k = max(nsamples)
  if min(inputs) < k:
    return [
      f"{net}.nsamples={nsamples!r}: expected at most {min(inputs)} with {net}.grouping="
      f"{grouping!r} (k nearest of each level's input points: data.num_points, then "
      f"{net}.npoints={npoints!r})"
    ]
  return []


def validate(config) -> None:
  """Raises one ConfigError listing every bad value of `config` (see `config_problems`)."""
  problems = config_problems(config)
  if problems:
    more = "".join(f"\n  {p}" for p in problems[1:])
    raise ConfigError(f"bad config: {problems[0]}{more}")
