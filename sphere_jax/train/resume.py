"""The config of a resumed run: the workdir's config.json, with the command line's changes on top.

A resumed run continues the run its workdir records, so its base is that workdir's
`config.json`, not the `--config` file (whose default, configs/synthetic.py, would silently
replace every earlier override). What the user typed applies on top: `--config.a.b=v`
overrides, and, when `--config FILE` itself was given, every field where that file differs
from config.json. The changes are listed for the user before anything runs.

Changes that the checkpoints cannot absorb are refused before anything runs:
* anything under `model` except the fields below, which choose how the same parameters are
  computed or initialised (restored values replace the initial ones): any other changes a
  parameter's shape, the parameter tree, or what the parameters mean;
* `data.num_workers`: the saved data-iterator state holds one entry per worker (grain);
* `train.ts_from`: it decides whether the saved optimizer state covers the t/s network;
* `train.stage`: it decides whether the checkpoints hold a rotation network at all.
"""

import ml_collections

# Model fields a resume may change: compute dtype, attention implementation, initialisers.
RESUMABLE_MODEL_FIELDS = (
  "model.dtype",
  "model.attention",
  "model.attention_chunk",
  "model.attention_implementation",
  "model.pos_embed_init",
  "model.dinov2.checkpoint",
  "model.dinov2.allow_random",
)
FIXED_FIELDS = ("data.num_workers", "train.ts_from", "train.stage")
IGNORED_FIELDS = ("workdir",)  # --workdir decides where the run is, not config.workdir


class ResumeError(ValueError):
  """A requested change that the workdir's checkpoints cannot resume with."""


def flatten(tree, prefix: str = "") -> dict:
  """{'a.b': value} of a nested dict/ConfigDict; tuples become lists (as in config.json)."""
  if isinstance(tree, ml_collections.ConfigDict):
    tree = tree.to_dict()
  out = {}
  for key, value in tree.items():
    path = f"{prefix}{key}"
    if isinstance(value, (dict, ml_collections.ConfigDict)):
      out.update(flatten(value, path + "."))
    else:
      out[path] = _plain(value)
  return out


def _plain(value):
  if isinstance(value, (tuple, list)):
    return [_plain(v) for v in value]
  return value


def requested_changes(saved, file_config=None, overrides: dict | None = None) -> dict:
  """{path: new value} of what differs from `saved`: the file's fields, then the overrides."""
  base = flatten(saved)
  changes = {}
  if file_config is not None:
    for path, value in flatten(file_config).items():
      if path in base and base[path] != value and path not in IGNORED_FIELDS:
        changes[path] = value
  for path, value in (overrides or {}).items():
    if path not in IGNORED_FIELDS and base.get(path, object()) != _plain(value):
      changes[path] = _plain(value)
  return changes


def resumed_config(saved, changes: dict, *, workdir: str = "") -> ml_collections.ConfigDict:
  """`saved` with `changes` applied; ResumeError naming every change a resume cannot take."""
  refused = [
    path
    for path in changes
    if (path.startswith("model.") and path not in RESUMABLE_MODEL_FIELDS) or path in FIXED_FIELDS
  ]
  base = flatten(saved)
  if refused:
    lines = "\n".join(f"  {p}: {base.get(p, '(unset)')!r} -> {changes[p]!r}" for p in refused)
    raise ResumeError(
      f"cannot resume {workdir or 'the run'} with these changes to its config.json:\n{lines}\n"
      "they change the model's parameters (or the saved data-iterator state), so its "
      "checkpoints cannot be restored. Drop them, or train a new run in another --workdir."
    )
  tree = saved.to_dict() if isinstance(saved, ml_collections.ConfigDict) else dict(saved)
  for path, value in changes.items():
    node = tree
    *parents, leaf = path.split(".")
    for key in parents:
      node = node.setdefault(key, {})
    node[leaf] = value
  return ml_collections.ConfigDict(tree)


def describe_changes(saved, changes: dict) -> list[str]:
  """Lines 'path: old -> new' for the user."""
  base = flatten(saved)
  return [f"  {p}: {base.get(p, '(unset)')!r} -> {v!r}" for p, v in sorted(changes.items())]
