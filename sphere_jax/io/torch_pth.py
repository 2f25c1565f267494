"""Torch-free reader of `torch.save` state dicts (.pth): a zip of one pickle plus raw storages.

A `torch.save` file (torch >= 1.6) is a zip holding `<name>/data.pkl` and one raw file
`<name>/data/<key>` per storage (torch/serialization.py `_save`). The pickle names torch's tensor
rebuild functions and storage types; here they resolve to NumPy twins through the project's
restricted unpickler (`safe_pickle.SafeUnpickler`, plain data only), extended by exactly those
globals, and each storage is mapped to NumPy from its raw bytes, honouring dtype, size, stride,
storage offset and the archive's byte order. torch is never imported and no pickled code runs:
any other global is refused with an error naming the file and the global. Every error is a
`CheckpointError` naming the file.
"""

import collections
import os
import pickle
import re
import zipfile
from collections.abc import Callable, Mapping

import numpy as np

from sphere_jax.io import safe_pickle

_TORCH_STORAGE_DTYPES = {
  "FloatStorage": np.dtype(np.float32),
  "DoubleStorage": np.dtype(np.float64),
  "HalfStorage": np.dtype(np.float16),
  "BFloat16Storage": None,  # ml_dtypes.bfloat16, resolved lazily
  "LongStorage": np.dtype(np.int64),
  "IntStorage": np.dtype(np.int32),
  "ShortStorage": np.dtype(np.int16),
  "CharStorage": np.dtype(np.int8),
  "ByteStorage": np.dtype(np.uint8),
  "BoolStorage": np.dtype(np.bool_),
}
# torch's legacy (pre-1.6) format opens with pickle.dump(0x1950A86A20F9469CFC6C, protocol=2).
_LEGACY_TORCH_HEAD = b"\x80\x02\x8a\x0a" + (0x1950A86A20F9469CFC6C).to_bytes(10, "little")


class CheckpointError(ValueError):
  """A checkpoint file that cannot be read, or (raised by the importers that read it, such as
  `sphere_jax.models.dinov2_weights`) does not fit the model; the message names why."""


class _StorageType(collections.namedtuple("_StorageType", "name")):
  """Stands in for `torch.FloatStorage` etc. inside the unpickler."""

  @property
  def dtype(self) -> np.dtype:
    if self.name == "BFloat16Storage":
      import ml_dtypes  # a JAX dependency; only needed for bfloat16 checkpoints

      return np.dtype(ml_dtypes.bfloat16)
    return _TORCH_STORAGE_DTYPES[self.name]


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks, *_):
  """NumPy twin of torch._utils._rebuild_tensor_v2: a strided view into a storage, copied."""
  del requires_grad, backward_hooks
  size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
  if len(size) != len(stride) or storage_offset < 0 or any(s < 0 for s in stride):
    raise pickle.UnpicklingError(f"bad tensor geometry size={size} stride={stride}")
  if 0 not in size:
    last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.size:
      raise pickle.UnpicklingError(
        f"tensor size={size} stride={stride} offset={storage_offset} runs past its storage of "
        f"{storage.size} elements"
      )
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(
      storage[storage_offset:], shape=size, strides=tuple(s * item for s in stride)
    )
    return np.array(view, order="C")
  return np.zeros(size, storage.dtype)


def _rebuild_parameter(data, requires_grad, backward_hooks, *_):
  del requires_grad, backward_hooks
  return data


class _RestrictedUnpickler(safe_pickle.SafeUnpickler):
  """`safe_pickle.SafeUnpickler` (plain data only) plus torch's rebuild functions (as NumPy
  twins) and `torch.*Storage` (as `_StorageType` markers); any other global is refused."""

  allowed: Mapping[tuple[str, str], Callable] = {
    **safe_pickle.ALLOWED_GLOBALS,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
  }

  def __init__(self, file, load_storage: Callable[[_StorageType, str, int], np.ndarray]):
    super().__init__(file)
    self._load_storage = load_storage

  def find_class(self, module: str, name: str):
    if module == "torch" and name in _TORCH_STORAGE_DTYPES:
      return _StorageType(name)
    return super().find_class(module, name)

  def persistent_load(self, pid):
    if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
      raise pickle.UnpicklingError(f"unsupported persistent id {pid!r}")
    _, storage_type, key, _location, numel = pid
    if not isinstance(storage_type, _StorageType):
      raise pickle.UnpicklingError(f"unsupported storage type {storage_type!r}")
    return self._load_storage(storage_type, str(key), int(numel))


def read_torch_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
  """Reads a `torch.save`d state dict (zip format) into NumPy arrays, without torch.

  Args:
    path: the .pth file.

  Returns:
    {key: array} in the file's order, each array a C-contiguous copy with the tensor's dtype
    (bfloat16 as `ml_dtypes.bfloat16`).

  Raises:
    CheckpointError: naming the file, for a legacy (pre-zip) or corrupt file, a disallowed
      pickled global, or a top level that is not a flat dict of tensors.
  """
  path = os.fspath(path)
  try:
    if not zipfile.is_zipfile(path):
      with open(path, "rb") as f:
        head = f.read(len(_LEGACY_TORCH_HEAD))
      if head == _LEGACY_TORCH_HEAD:
        raise CheckpointError(
          f"{path}: legacy (pre-zip) torch serialization is not supported; re-save it with "
          "torch.save(state_dict, path) from torch >= 1.6"
        )
      raise CheckpointError(f"{path}: not a torch.save zip archive")
    with zipfile.ZipFile(path) as archive:
      return _read_archive(archive, path)
  except CheckpointError:
    raise
  except zipfile.BadZipFile as e:
    raise CheckpointError(f"{path}: corrupt zip archive ({e})") from e
  except (pickle.UnpicklingError, EOFError, AttributeError, TypeError, ValueError) as e:
    raise CheckpointError(f"{path}: {e}") from e


def _read_archive(archive: zipfile.ZipFile, path: str) -> dict[str, np.ndarray]:
  pickles = [n for n in archive.namelist() if re.fullmatch(r"[^/]+/data\.pkl", n)]
  if len(pickles) != 1:
    raise CheckpointError(f"{path}: expected one '<name>/data.pkl' record, found {pickles}")
  prefix = pickles[0][: -len("data.pkl")]
  byteorder = "little"
  if f"{prefix}byteorder" in archive.namelist():
    byteorder = archive.read(f"{prefix}byteorder").decode().strip()
  storages: dict[str, np.ndarray] = {}

  def load_storage(storage_type: _StorageType, key: str, numel: int) -> np.ndarray:
    if key not in storages:
      record = f"{prefix}data/{key}"
      try:
        raw = archive.read(record)
      except KeyError:
        raise pickle.UnpicklingError(f"storage record '{record}' is missing") from None
      dtype = storage_type.dtype
      if len(raw) != numel * dtype.itemsize:
        raise pickle.UnpicklingError(
          f"storage record '{record}' holds {len(raw)} bytes, expected {numel} x "
          f"{dtype.itemsize} ({storage_type.name})"
        )
      array = np.frombuffer(raw, dtype.newbyteorder("<" if byteorder == "little" else ">"))
      storages[key] = array.astype(dtype, copy=False)
    return storages[key]

  with archive.open(pickles[0]) as f:
    obj = _RestrictedUnpickler(f, load_storage).load()
  if not isinstance(obj, dict):
    raise CheckpointError(f"{path}: top level is {type(obj).__name__}, expected a state dict")
  for key, value in obj.items():
    if not isinstance(value, np.ndarray):
      raise CheckpointError(
        f"{path}: entry '{key}' is a {type(value).__name__}, expected a tensor (is this a "
        "training checkpoint? pass the plain state dict, e.g. the torch-hub *_pretrain.pth)"
      )
  return dict(obj)
