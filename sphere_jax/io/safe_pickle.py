"""The one restricted unpickler of the project: plain data in, never code run from a data file.

NOCS result files, `*_label.pkl` labels, segmentation results and the obj_models point files are
pickles by convention, and a plain `pickle.load` runs whatever callable a file names (a
`__reduce__` returning `os.system` executes before any check). Every pickle the project reads goes
through `read` (or, for torch checkpoints, a subclass of `SafeUnpickler`), which resolves a global
only when it is on the allow-list below; any other global is refused with `UnsafePickleError`
naming the file and the global ('module.name') *before* anything is called.

Allowed, and why each one is harmless:

* Opcode-level data (no global at all): None, bool, int, float, str, bytes (protocol >= 3),
  tuple, list, dict, and memo references.
* `builtins` (`__builtin__` in Python 2 pickles) `set`, `frozenset`, `bytearray`, `complex`
  (protocols 0-2 spell these as calls), `object`, `dict`, `list`, `tuple` (the bases
  `_reconstructor` names), and `collections.OrderedDict`: constructors of containers and numbers
  that run no user code.
* `_codecs.encode` with the latin-1 codec only: protocols 0-2 encode `bytes` (and NumPy's raw
  array data) as `_codecs.encode(text, 'latin1')`; any other codec is refused.
* `copy_reg._reconstructor` / `copyreg._reconstructor` (Python 2 protocol 0-1 objects), only to
  build one of the allowed types from `object` or a builtin container.
* NumPy arrays, dtypes and scalars: `numpy.ndarray`, `numpy.dtype`,
  `numpy.core.multiarray._reconstruct` (NumPy 1 and Python 2 files), its NumPy 2 spelling
  `numpy._core.multiarray._reconstruct`, `numpy.core.multiarray.scalar` / `numpy._core...scalar`
  and `numpy.core.numeric._frombuffer` / `numpy._core.numeric._frombuffer` (protocol 5). They
  build an array or scalar from a shape, a dtype and raw bytes; object arrays hold elements that
  are themselves unpickled under these rules. The names map straight to NumPy 2's functions, so
  the deprecated `numpy.core` module is never imported.

Python 2 pickles (NOCS's own files) store `str` as bytes of unknown encoding: a file that the
default ASCII decoding rejects is read again with latin-1, the encoding NumPy documents for Python
2 array data. Persistent ids are refused (the default `pickle.Unpickler` behaviour).

What is not checked here: sizes. A file can still describe a large array (its bytes must then be
in the file, except for an uninitialised `numpy.ndarray(shape)`, which fails with MemoryError).
"""

import copyreg
import io
import os
import pickle
from collections import OrderedDict
from collections.abc import Callable, Mapping
from typing import Any, BinaryIO

import numpy as np
from numpy._core import multiarray as _multiarray
from numpy._core import numeric as _numeric


class UnsafePickleError(pickle.UnpicklingError, ValueError):
  """A pickle names a global outside the allow-list; the message names it (and the file)."""

  def __init__(self, message: str, global_name: str):
    super().__init__(message)
    self.global_name = global_name


class PickleReadError(ValueError):
  """A file that is not a readable pickle (truncated, corrupt); the message names the file."""


def _latin1_encode(text: str, encoding: str = "utf-8", errors: str = "strict") -> bytes:
  """`_codecs.encode`, the way protocols 0-2 spell bytes: the latin-1 codec and nothing else."""
  if encoding.lower().replace("_", "-") not in ("latin1", "latin-1", "iso-8859-1"):
    raise UnsafePickleError(
      f"refusing global '_codecs.encode' with codec {encoding!r} (only latin1 spells bytes)",
      "_codecs.encode",
    )
  return text.encode("latin1", errors)


# Types an allowed `_reconstructor` may build, and the bases it may build them from.
_RECONSTRUCTIBLE = (OrderedDict, set, frozenset, bytearray, complex)
_RECONSTRUCT_BASES = (object, dict, list, tuple, set, frozenset, bytearray, complex)


def _safe_reconstructor(cls, base, state):
  """copyreg._reconstructor restricted to the allowed container types."""
  if cls not in _RECONSTRUCTIBLE or base not in _RECONSTRUCT_BASES:
    raise UnsafePickleError(
      f"refusing global 'copyreg._reconstructor' building {cls!r} from {base!r}",
      "copyreg._reconstructor",
    )
  return copyreg._reconstructor(cls, base, state)


def _pairs(modules: tuple[str, ...], name: str, value: Any) -> dict[tuple[str, str], Any]:
  return {(module, name): value for module in modules}


_NUMPY_MULTIARRAY = ("numpy.core.multiarray", "numpy._core.multiarray")
_NUMPY_NUMERIC = ("numpy.core.numeric", "numpy._core.numeric")
_BUILTINS = ("builtins", "__builtin__")

ALLOWED_GLOBALS: Mapping[tuple[str, str], Any] = {
  **_pairs(_BUILTINS, "set", set),
  **_pairs(_BUILTINS, "frozenset", frozenset),
  **_pairs(_BUILTINS, "bytearray", bytearray),
  **_pairs(_BUILTINS, "complex", complex),
  **_pairs(_BUILTINS, "object", object),
  **_pairs(_BUILTINS, "dict", dict),
  **_pairs(_BUILTINS, "list", list),
  **_pairs(_BUILTINS, "tuple", tuple),
  ("collections", "OrderedDict"): OrderedDict,
  ("_codecs", "encode"): _latin1_encode,
  **_pairs(("copyreg", "copy_reg"), "_reconstructor", _safe_reconstructor),
  ("numpy", "ndarray"): np.ndarray,
  ("numpy", "dtype"): np.dtype,
  **_pairs(_NUMPY_MULTIARRAY, "_reconstruct", _multiarray._reconstruct),
  **_pairs(_NUMPY_MULTIARRAY, "scalar", _multiarray.scalar),
  **_pairs(_NUMPY_NUMERIC, "_frombuffer", _numeric._frombuffer),
}


class SafeUnpickler(pickle.Unpickler):
  """A `pickle.Unpickler` that resolves only `allowed` globals.

  Subclasses extend the allow-list by overriding `allowed` (a mapping (module, name) -> object)
  or `find_class`, falling back to `super().find_class`; the torch checkpoint importer does so for
  torch's tensor rebuild functions and storage types.
  """

  allowed: Mapping[tuple[str, str], Any] = ALLOWED_GLOBALS

  def find_class(self, module: str, name: str) -> Any:
    found = self.allowed.get((module, name))
    if found is None:
      raise UnsafePickleError(
        f"refusing global '{module}.{name}': only plain data (builtin containers and scalars, "
        "NumPy arrays, dtypes and scalars) may be unpickled",
        f"{module}.{name}",
      )
    return found


def _loads(data: bytes, encoding: str, unpickler: Callable[..., pickle.Unpickler]) -> Any:
  return unpickler(io.BytesIO(data), encoding=encoding).load()


def read(
  source: str | os.PathLike | BinaryIO,
  *,
  what: str = "pickle",
  unpickler: Callable[..., pickle.Unpickler] = SafeUnpickler,
) -> Any:
  """Unpickles a file (a path or a binary file object) under the allow-list of `SafeUnpickler`.

  Args:
    source: the file; a file object is read to its end.
    what: what the file is, for messages ('label file', 'result file', ...).
    unpickler: a `SafeUnpickler` subclass with a wider allow-list.

  Returns:
    The unpickled object.

  Raises:
    OSError: the path cannot be opened (FileNotFoundError names it).
    UnsafePickleError: the file names a global outside the allow-list; nothing it names was run.
    PickleReadError: the file is not a readable pickle (truncated, corrupt).
  """
  if isinstance(source, (str, os.PathLike)):
    name = os.fspath(source)
    with open(name, "rb") as f:
      data = f.read()
  else:
    name = getattr(source, "name", "<file object>")
    data = source.read()
  try:
    try:
      return _loads(data, "ASCII", unpickler)
    except UnicodeDecodeError:  # a Python 2 str that is not ASCII: NumPy's advice is latin1
      return _loads(data, "latin1", unpickler)
  except UnsafePickleError as e:
    raise UnsafePickleError(f"{name}: {what}: {e}", e.global_name) from None
  except Exception as e:  # noqa: BLE001 (any failure of a malformed stream: name the file)
    raise PickleReadError(f"{name}: cannot unpickle {what} ({type(e).__name__}: {e})") from e
