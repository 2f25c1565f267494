"""Named variants of a config: `--config FILE:name=value[,name=value...]`, no copied files.

Each config file's `get_config(arg=None)` ends in `apply(config, arg)`. `arg` holds
comma-separated items; an item is

- a paper ablation switch (`SWITCHES`: the one table of them, rendered by `markdown_table`
  into docs/ablations.md), which sets one schema field, e.g. `loss=l2` -> `loss.name = "l2"`;
- a preset (`PRESETS`): `stage=ts` (step 1 of the paper configs' two-step recipe: the t/s
  network alone, VI-Net's way) or `size=tiny|quick`, which shrinks every size of the config;
- a bare name (`NAMED`): `plus`, this project's own improvements over the paper (the paper
  configs hold only the paper's and its predecessors' choices), e.g. `configs/real275.py:plus`.

Dotted field paths (`model.nside=4`) are refused here: absl's `--config.model.nside=4` is the
one way to set a single field, and a variant's name stays one of a short, listed set (it also
names the workdir). A variant's default workdir is the base's with the arg appended
(`workdirs/real275-loss=l2`), so a variant never resumes into its base's checkpoints.
"""

from typing import NamedTuple

import ml_collections

from sphere_jax.config import checks


class Switch(NamedTuple):
  """One ablation switch: the schema field it sets and the paper's table it ablates."""

  field: str
  table: str
  values: tuple[str, ...] = ()  # the built-in values; () = the schema's CHOICES for the field


_BOOL = ("true", "false")

# The paper's ablation switches (and two model switches this project adds), by short name.
SWITCHES = {
  "loss": Switch(
    "loss.name", "loss-function table", ("l1", "smooth_l1", "hyperbolic_l1", "l2", "hyperbolic_l2")
  ),
  "grid": Switch("model.grid", "spherical-grid table"),
  "backbone": Switch("model.point_backbone", "point-backbone and point-feature tables"),
  "image": Switch("model.image_features", "image-feature table"),
  "rgb": Switch("model.use_rgb", "point-feature table (RGB feature)", _BOOL),
  "radius": Switch("model.use_radius", "point-feature table (radius feature)", _BOOL),
  "layers": Switch("model.num_layers", "encoder-depth table (L)", ("0", "2", "4", "6", "8")),
  "attention": Switch("model.attention", "not in the paper: attention kernels"),
  "head": Switch("model.nocs_head", "not in the paper: NOCS head per class or shared"),
  "grouping": Switch(
    "model.pointnet2.grouping",
    "not a paper table: ColorPointNet++ grouping, kNN (the paper's text) or ball query",
  ),
  "ts_grouping": Switch(
    "model.tsnet.grouping", "not a paper table: t/s net grouping, ball query (VI-Net's) or kNN"
  ),
  "pos_embed": Switch(
    "model.pos_embed_init", "not in the paper: position-embedding start (`plus`: anchor_fourier)"
  ),
  "class_embed": Switch(
    "model.class_embedding", "not in the paper: class embedding (`plus`: true)", _BOOL
  ),
}


def plus(c: ml_collections.ConfigDict) -> None:
  """This project's own improvements over the paper (docs/decisions.md, "The plus variant").

  The paper configs hold only the paper's and its predecessors' choices; each change here was
  measured better on the CPU default (README "Results", docs/decisions.md), where the rotation
  network has no DINOv2, and is not known to help at the paper's scale.
  """
  c.model.pos_embed_init = "anchor_fourier"  # neighbouring cells start alike
  c.model.class_embedding = True  # the category told to every cell token


NAMED = {"plus": plus}


def ts_stage(c: ml_collections.ConfigDict) -> None:
  """Step 1 of VI-Net's recipe: the t/s network trained alone (VI-Net `train.py --mode ts`).

  No rotation network (and so no DINOv2) is built; the batch is VI-Net's 128
  (`config/base.yaml` `train_dataloader.bs`, shared by its two modes) and the schedule stays the
  base's, which for the paper configs is VI-Net's (the same file: Adam lr 1e-3, betas (0.5,
  0.999), eps 1e-6, WarmupCosineLR over 200K iterations with a 2000-iteration warm-up). Step 2 is
  the rotation run on this run's frozen t/s network: `--config.train.ts_from=<this workdir>`.
  """
  c.train.stage = "ts"
  c.train.batch_size = 128


def tiny(c: ml_collections.ConfigDict) -> None:
  """Every size cut for test speed: nside 2 (48 cells), N = 128, one PointNet++ level."""
  c.data.num_points = 128
  c.data.num_workers = 0  # decode in the main process: no spawned grain workers
  c.data.synthetic.num_train = 8
  c.data.synthetic.num_test = 4
  c.data.synthetic.seed = 0
  if c.data.name == "synthetic":  # another set than the base's: never the base's folders
    c.data.root += "-tiny"
    c.data.records = c.data.records and c.data.records + "-tiny"
  m = c.model
  m.nside = 2
  m.image_features = "none"
  m.width = 32
  m.num_layers = 1
  m.num_heads = 2
  m.crop_size = 32
  # Both PointNet++ get one set-abstraction level (the paper's have four).
  for net, radius in ((m.pointnet2, 0.2), (m.tsnet, 0.04)):
    net.npoints = (32,)
    net.radii = ((radius,),)
    net.nsamples = (8,)
    net.sa_mlps = ((16,),)
    net.fp_mlps = ((16,),)
  t = c.train
  t.batch_size = 8
  t.num_steps = 8
  t.warmup_steps = 4
  t.log_every = 2
  t.checkpoint_every = 4
  t.keep_checkpoints = 3
  c.eval.batch_size = 4
  c.eval.ransac_hypotheses = 16


def quick(c: ml_collections.ConfigDict) -> None:
  """The same code paths at a fraction of the cost (benchmarks): each switch stays as it is."""
  c.data.num_points = 512
  m = c.model
  m.nside = min(m.nside, 4)
  m.width = min(m.width, 64)
  m.num_layers = min(m.num_layers, 2)
  m.dinov2.depth = min(m.dinov2.depth, 1)
  m.crop_size = 112 if m.image_features != "none" else m.crop_size
  m.pointnet2.npoints = (128, 64, 32, 16)
  m.pointnet2.nsamples = (8, 16)


# Applied in this order whatever the arg's order, so `size=` shrinks what `stage=` set.
PRESETS = {"stage": {"ts": ts_stage}, "size": {"tiny": tiny, "quick": quick}}


def parse_arg(arg: str | None) -> list[tuple[str, str | None]]:
  """'plus,loss=l2,size=tiny' -> [('plus', None), ('loss', 'l2'), ('size', 'tiny')]; None or
  '' -> [].

  Raises:
    ConfigError: a pair without '=' (other than a `NAMED` variant), an unknown name (the known
      ones are listed), a name given twice, or a value outside the name's choices.
  """
  if not arg:
    return []
  pairs = []
  for text in arg.split(","):
    name, sep, value = (part.strip() for part in text.partition("="))
    if name in NAMED and not sep:
      if name in (n for n, _ in pairs):
        raise checks.ConfigError(f"config arg {arg!r}: {name!r} is given twice")
      pairs.append((name, None))
      continue
    if not sep or not name or not value:
      raise checks.ConfigError(f"config arg {arg!r}: expected name=value pairs, got {text!r}")
    if name not in SWITCHES and name not in PRESETS:
      known = ", ".join(list(SWITCHES) + list(PRESETS) + list(NAMED))
      hint = " (set single fields with --config.a.b=value)" if "." in name else ""
      raise checks.ConfigError(f"config arg {arg!r}: unknown name {name!r}{hint}; known: {known}")
    if name in (n for n, _ in pairs):
      raise checks.ConfigError(f"config arg {arg!r}: {name!r} is given twice")
    allowed = choices(name)
    # A registry field also takes a fork's registered name: validation checks it there.
    registry = name in SWITCHES and SWITCHES[name].field in checks.REGISTRY_FIELDS
    if not registry and value not in allowed:
      raise checks.ConfigError(
        f"config arg {arg!r}: {name}={value!r}: expected one of {'|'.join(allowed)}"
      )
    pairs.append((name, value))
  return pairs


def choices(name: str) -> tuple[str, ...]:
  """The built-in values of `name` (a registry field takes a fork's registered names too)."""
  if name in PRESETS:
    return tuple(PRESETS[name])
  switch = SWITCHES[name]
  return switch.values or checks.CHOICES[switch.field]


def apply(config: ml_collections.ConfigDict, arg: str | None) -> ml_collections.ConfigDict:
  """`config` with the variants of `arg` applied (in place; returned for `return apply(c, arg)`).

  Order, whatever the arg's: a `NAMED` variant, then the presets (`stage`, then `size`), then
  the switches, so a switch given beside `plus` or `size=` wins over what they set.
  """
  pairs = parse_arg(arg)
  given = dict(pairs)
  for name in NAMED:
    if name in given:
      NAMED[name](config)
  for name in PRESETS:
    if name in given:
      PRESETS[name][given[name]](config)
  for name, value in pairs:
    if name in SWITCHES:
      _set(config, SWITCHES[name].field, value)
  if pairs:
    items = (n if v is None else f"{n}={v}" for n, v in pairs)
    config.workdir = f"{config.workdir}-{','.join(items)}"
  return config


def _set(config: ml_collections.ConfigDict, field: str, text: str) -> None:
  *parents, last = field.split(".")
  node = config
  for key in parents:
    node = node[key]
  current = node[last]
  if isinstance(current, bool):
    node[last] = text == "true"
  elif isinstance(current, int):
    node[last] = int(text)
  else:
    node[last] = text


def markdown_table() -> str:
  """The switch table as docs/ablations.md shows it (tests/test_config.py keeps them equal)."""
  default = _defaults()
  rows = ["| name | sets | values (schema default **bold**) | ablates |", "|---|---|---|---|"]
  for name, switch in SWITCHES.items():
    values = choices(name)
    shown = ", ".join(f"**{v}**" if v == default[switch.field] else v for v in values)
    rows.append(f"| `{name}` | `{switch.field}` | {shown} | {switch.table} |")
  return "\n".join(rows)


def _defaults() -> dict[str, str]:
  from sphere_jax.config import schema

  c = schema.default_config()
  out = {}
  for switch in SWITCHES.values():
    node = c
    for key in switch.field.split("."):
      node = node[key]
    out[switch.field] = str(node).lower() if isinstance(node, bool) else str(node)
  return out
