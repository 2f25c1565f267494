"""Import of DINOv2 checkpoints into the layout of `sphere_jax.models.dinov2.DinoV2`.

Two sources hold the same ViT weights under different names:

* the torch-hub checkpoint `dinov2_vits14_pretrain.pth`, a plain state dict written by
  `torch.save`, with the official facebookresearch/dinov2 names (`blocks.3.attn.qkv.weight`,
  ...), read without torch by `sphere_jax.io.torch_pth`;
* the Hugging Face `facebook/dinov2-small` `model.safetensors`, with `Dinov2Model` names
  (`encoder.layer.3.attention.attention.query.weight`, ...; transformers' own
  convert_dinov2_to_hf.py defines the renaming, including the split of `qkv` into query, key,
  value in that order). transformers >= 5 renames the attention layers to `attention.q_proj` etc.
  at load time; both spellings are accepted.

This module renames both to our parameter paths and checks every key. All errors are
`CheckpointError`s (re-exported here with `read_torch_state_dict`) naming the file and the
offending key. Conversion to our layout: Linear weights (out, in) -> kernels (in, out); the patch
Conv2d weight (D, 3, p, p) -> (p, p, 3, D); LayerNorm weight -> scale.
"""

import collections
import os
import re
import zipfile
from collections.abc import Mapping

import numpy as np

from sphere_jax.io.torch_pth import CheckpointError, read_torch_state_dict

# Our parameter path -> array, with blocks under integer keys as `nnx.List` stores them.
type FlatParams = dict[tuple[str | int, ...], np.ndarray]


# --- official names <-> our layout ---------------------------------------------------------------


def _same(x: np.ndarray) -> np.ndarray:
  return x


def _linear(w: np.ndarray) -> np.ndarray:
  return w.T  # torch Linear (out, in) -> Flax kernel (in, out)


def _conv(w: np.ndarray) -> np.ndarray:
  return w.transpose(2, 3, 1, 0)  # torch Conv2d (out, in, kh, kw) -> Flax (kh, kw, in, out)


_TOP = {
  "cls_token": (("cls_token",), _same),
  "pos_embed": (("pos_embed",), _same),
  "mask_token": (("mask_token",), _same),
  "patch_embed.proj.weight": (("patch_embed", "kernel"), _conv),
  "patch_embed.proj.bias": (("patch_embed", "bias"), _same),
  "norm.weight": (("norm", "scale"), _same),
  "norm.bias": (("norm", "bias"), _same),
}
_BLOCK = {
  "norm1.weight": (("norm1", "scale"), _same),
  "norm1.bias": (("norm1", "bias"), _same),
  "attn.qkv.weight": (("attn", "qkv", "kernel"), _linear),
  "attn.qkv.bias": (("attn", "qkv", "bias"), _same),
  "attn.proj.weight": (("attn", "proj", "kernel"), _linear),
  "attn.proj.bias": (("attn", "proj", "bias"), _same),
  "ls1.gamma": (("ls1", "gamma"), _same),
  "norm2.weight": (("norm2", "scale"), _same),
  "norm2.bias": (("norm2", "bias"), _same),
  "mlp.fc1.weight": (("mlp", "fc1", "kernel"), _linear),
  "mlp.fc1.bias": (("mlp", "fc1", "bias"), _same),
  "mlp.fc2.weight": (("mlp", "fc2", "kernel"), _linear),
  "mlp.fc2.bias": (("mlp", "fc2", "bias"), _same),
  "ls2.gamma": (("ls2", "gamma"), _same),
}
_BLOCK_KEY = re.compile(r"blocks\.(?:\d+\.)?(\d+)\.(.+)")  # `blocks.c.i.` when block_chunks > 0


def official_key(path: tuple[str | int, ...]) -> str:
  """The official (torch-hub) state-dict key of one of our parameter paths, for messages."""
  inverse = {ours: name for name, (ours, _) in _TOP.items()}
  if path in inverse:
    return inverse[path]
  if len(path) > 2 and path[0] == "blocks":
    inverse = {ours: name for name, (ours, _) in _BLOCK.items()}
    if tuple(path[2:]) in inverse:
      return f"blocks.{path[1]}.{inverse[tuple(path[2:])]}"
  return "/".join(map(str, path))


def params_from_official(state_dict: Mapping[str, np.ndarray], source: str) -> FlatParams:
  """Converts an official-named DINOv2 state dict to our layout, checking every key.

  Args:
    state_dict: {official key: array}, e.g. from `read_torch_state_dict`.
    source: the file name, for error messages.

  Returns:
    {our parameter path: float32 array}.

  Raises:
    CheckpointError: for an unexpected key, a block missing one of its parameters, or a missing
      top-level parameter, naming the key and `source`.
  """
  out: FlatParams = {}
  blocks: dict[int, set[str]] = collections.defaultdict(set)
  for key, value in state_dict.items():
    if key in _TOP:
      ours, fn = _TOP[key]
    elif (m := _BLOCK_KEY.fullmatch(key)) and m.group(2) in _BLOCK:
      index, name = int(m.group(1)), m.group(2)
      blocks[index].add(name)
      ours, fn = ("blocks", index, *_BLOCK[name][0]), _BLOCK[name][1]
    else:
      raise CheckpointError(
        f"{source}: unexpected key '{key}' (shape {np.shape(value)}); expected the DINOv2 ViT "
        "keys of dinov2_vits14_pretrain.pth (no register tokens, no heads)"
      )
    if ours in out:
      raise CheckpointError(f"{source}: key '{key}' appears twice (chunked and unchunked blocks?)")
    out[ours] = np.ascontiguousarray(fn(np.asarray(value)), dtype=np.float32)
  for key in _TOP:
    if _TOP[key][0] not in out:
      raise CheckpointError(f"{source}: missing key '{key}'")
  depth = max(blocks, default=-1) + 1
  for i in range(depth):
    for name in _BLOCK:
      if name not in blocks.get(i, ()):
        raise CheckpointError(f"{source}: missing key 'blocks.{i}.{name}'")
  return out


# --- Hugging Face names -> official names --------------------------------------------------------

_HF_TOP = {
  "embeddings.cls_token": "cls_token",
  "embeddings.mask_token": "mask_token",
  "embeddings.position_embeddings": "pos_embed",
  "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
  "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
  "layernorm.weight": "norm.weight",
  "layernorm.bias": "norm.bias",
}
_HF_BLOCK = {
  "norm1": "norm1",
  "norm2": "norm2",
  "mlp.fc1": "mlp.fc1",
  "mlp.fc2": "mlp.fc2",
  "attention.output.dense": "attn.proj",
  "attention.o_proj": "attn.proj",  # transformers >= 5 spelling
}
_HF_QKV = {  # legacy Hub spelling, then transformers >= 5
  "attention.attention.query": 0,
  "attention.attention.key": 1,
  "attention.attention.value": 2,
  "attention.q_proj": 0,
  "attention.k_proj": 1,
  "attention.v_proj": 2,
}
_HF_LAYER_KEY = re.compile(r"encoder\.layer\.(\d+)\.(.+)\.(weight|bias|lambda1)")


def official_from_hf(tensors: Mapping[str, np.ndarray], source: str) -> dict[str, np.ndarray]:
  """Renames a Hugging Face `Dinov2Model` state dict to the official names (inverse of
  transformers' convert_dinov2_to_hf.py): query/key/value are concatenated back into `qkv`.

  Raises:
    CheckpointError: for an unexpected or missing key or mismatched query/key/value, naming the
      Hugging Face key and `source`.
  """
  out: dict[str, np.ndarray] = {}
  qkv: dict[tuple[int, str], dict[int, tuple[str, np.ndarray]]] = collections.defaultdict(dict)
  for key, value in tensors.items():
    m = _HF_LAYER_KEY.fullmatch(key)
    if key in _HF_TOP:
      out[_HF_TOP[key]] = value
    elif m and m.group(2) in _HF_BLOCK and m.group(3) != "lambda1":
      out[f"blocks.{m.group(1)}.{_HF_BLOCK[m.group(2)]}.{m.group(3)}"] = value
    elif m and m.group(2) in ("layer_scale1", "layer_scale2") and m.group(3) == "lambda1":
      out[f"blocks.{m.group(1)}.ls{m.group(2)[-1]}.gamma"] = value
    elif m and m.group(2) in _HF_QKV and m.group(3) != "lambda1":
      qkv[(int(m.group(1)), m.group(3))][_HF_QKV[m.group(2)]] = (key, value)
    else:
      raise CheckpointError(
        f"{source}: unexpected key '{key}' (shape {np.shape(value)}); expected the keys of a "
        "Hugging Face Dinov2Model (facebook/dinov2-small model.safetensors, no registers)"
      )
  for (layer, kind), parts in sorted(qkv.items()):
    for j, name in enumerate(("query", "key", "value")):
      if j not in parts:
        raise CheckpointError(
          f"{source}: missing key 'encoder.layer.{layer}.attention.attention.{name}.{kind}'"
        )
    shapes = {parts[j][0]: np.shape(parts[j][1]) for j in range(3)}
    if len(set(shapes.values())) != 1:
      raise CheckpointError(f"{source}: query/key/value shapes differ: {shapes}")
    out[f"blocks.{layer}.attn.qkv.{kind}"] = np.concatenate([parts[j][1] for j in range(3)], 0)
  # Report missing keys under their Hugging Face names, which is what the file should hold.
  layers = {int(m.group(1)) for k in tensors if (m := _HF_LAYER_KEY.fullmatch(k))}
  for hf_key, key in _HF_TOP.items():
    if key not in out:
      raise CheckpointError(f"{source}: missing key '{hf_key}'")
  for layer in range(max(layers, default=-1) + 1):
    for name in _BLOCK:
      if f"blocks.{layer}.{name}" not in out:
        raise CheckpointError(f"{source}: missing key 'encoder.layer.{layer}.{_hf_name(name)}'")
  return out


def _hf_name(official: str) -> str:
  """Legacy Hub name of an official in-block key, for messages (qkv is reported as query)."""
  stem, kind = official.rsplit(".", 1)
  if stem == "attn.qkv":
    return f"attention.attention.query.{kind}"
  if official in ("ls1.gamma", "ls2.gamma"):
    return f"layer_scale{official[2]}.lambda1"
  hf = {v: k for k, v in reversed(_HF_BLOCK.items())}[stem]  # prefer the legacy spelling
  return f"{hf}.{kind}"


def load_dinov2_weights(path: str | os.PathLike) -> FlatParams:
  """Reads a DINOv2 checkpoint of either kind into our layout.

  Args:
    path: `dinov2_vits14_pretrain.pth` (torch.save zip) or a Hugging Face `model.safetensors`;
      the format is told by the file's content, not its name.

  Returns:
    {our parameter path: float32 array}, e.g. ('blocks', 3, 'attn', 'qkv', 'kernel').
    `dinov2.load_pretrained` checks it against a model's shapes.

  Raises:
    FileNotFoundError: if `path` does not exist.
    CheckpointError: naming the file and key, as the readers above.
  """
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"DINOv2 checkpoint not found: {path}")
  if zipfile.is_zipfile(path):
    return params_from_official(read_torch_state_dict(path), path)
  with open(path, "rb") as f:
    head = f.read(9)
  if len(head) == 9 and head[8:9] == b"{":  # safetensors: u64 header length, then JSON
    try:
      import safetensors.numpy
    except ImportError as e:
      raise CheckpointError(f"{path}: reading .safetensors needs `pip install safetensors`") from e
    try:
      tensors = safetensors.numpy.load_file(path)
    except Exception as e:  # safetensors raises its own SafetensorError
      raise CheckpointError(f"{path}: unreadable safetensors file ({e})") from e
    return params_from_official(official_from_hf(tensors, path), path)
  return params_from_official(read_torch_state_dict(path), path)  # raises a clear error
