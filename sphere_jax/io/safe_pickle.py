"""The one restricted unpickler of the project: plain data in, never code run, never a pointer read.

NOCS result files, `*_label.pkl` labels, segmentation results and the obj_models point files are
pickles by convention, and a plain `pickle.load` runs whatever callable a file names (a
`__reduce__` returning `os.system` executes before any check). Every pickle the project reads goes
through `read` (or, for torch checkpoints, a subclass of `SafeUnpickler`), which resolves a global
only when it is on the allow-list below; any other global is refused with `UnsafePickleError`
naming the file and the global ('module.name') *before* anything is called.

Allowed globals, and why each one is harmless (`ALLOWED_GLOBALS`; tests pin it as an exact set):

* Opcode-level data (no global at all): None, bool, int, float, str, bytes (protocol >= 3),
  tuple, list, dict, and memo references.
* `builtins` (`__builtin__` in Python 2 pickles) `set`, `frozenset`, `bytearray`, `complex`
  (protocols 0-2 spell these as calls), `object`, `dict`, `list`, `tuple` (the bases
  `_reconstructor` names), and `collections.OrderedDict`: constructors of containers and numbers
  that run no user code; `bytes` called without arguments (protocols 0-2 spell b'' so).
* `_codecs.encode` with the latin-1 codec only: protocols 0-2 encode `bytes` (and NumPy's raw
  array data) as `_codecs.encode(text, 'latin1')`; any other codec is refused.
* `copyreg._reconstructor` / `copy_reg._reconstructor` (Python 2 protocol 0-1 objects), only to
  build one of the allowed types from `object` or a builtin container.
* NumPy arrays, dtypes and scalars, through checked stand-ins of `numpy.dtype`,
  `numpy[._]core.multiarray._reconstruct` (NumPy 1, NumPy 2 and Python 2 files),
  `numpy[._]core.multiarray.scalar` and `numpy[._]core.numeric._frombuffer` (protocol 5);
  `numpy.ndarray` resolves to a name that `_reconstruct` accepts and that refuses to be called.

Memory safety. NumPy's pickle format hands the file a descriptor's internal state (BUILD of a
`numpy.dtype`: byte order, fields, item size, flags) and raw bytes to fill arrays with, so a
file using only the globals above could describe a structured dtype holding an object field
with its object flags cleared, and fill an array of it with bytes that NumPy then reads as
`PyObject*` pointers (a crash on printing, at best). So, while unpickling:

* no object dtype is built (`'O'`, or any dtype with an object field or sub-array): object
  arrays and object scalars are refused, whatever their elements;
* only the kinds b, i, u, f, c, S, U and V (void, structured, sub-array) are built, from a
  NumPy type string ('f4', 'V16'), never from a dict or list spec, and always as a copy (a
  BUILD on NumPy's shared float32 descriptor would change every float32 of the process);
* a dtype's BUILD state must equal, field by field and type by type, the state NumPy itself
  builds for that type string with that byte order (for a structured or sub-array dtype: for
  the dtype NumPy builds from the state's names, fields, offsets, titles and item size, whose
  item size must be the type string's); a dtype takes one BUILD;
* an array is built only from its bytes: `_frombuffer` and an ndarray's BUILD need exactly
  shape x item size bytes (never a list of objects), `_reconstruct` may only make the empty
  placeholder NumPy's own pickles make (shape (0,)), and `numpy.ndarray(shape)` (uninitialised
  memory) is refused; a BUILD on a NumPy scalar is refused.

Each refusal is an `UnsafePickleError` naming the file and the construct.

Python 2 pickles (NOCS's own files) store `str` as bytes of unknown encoding: a file that the
default ASCII decoding rejects is read again with latin-1, the encoding NumPy documents for Python
2 array data. Persistent ids are refused (the default unpickler's behaviour).

The unpickler is the standard library's Python implementation (`pickle._Unpickler`), whose BUILD
opcode can be checked before it runs; the data files are a few large arrays each, so the Python
opcode loop costs little beside reading the bytes. What is not checked here: sizes. A file can
still describe a large array, but its bytes must then be in the file.
"""

import copyreg
import io
import math
import os
import pickle
import re
from collections import OrderedDict
from collections.abc import Callable, Mapping
from typing import Any, BinaryIO

import numpy as np
from numpy._core import multiarray as _multiarray
from numpy._core import numeric as _numeric


class UnsafePickleError(pickle.UnpicklingError, ValueError):
  """A pickle names a global outside the allow-list, or describes memory NumPy would misread;
  the message names the construct (and the file)."""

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


def _empty_bytes(*args) -> bytes:
  """`bytes()`, the way protocols 0-2 spell b'' (an empty array's data)."""
  if args:
    raise UnsafePickleError(
      f"refusing global 'builtins.bytes' with arguments {args!r} (only bytes() spells b'')",
      "builtins.bytes",
    )
  return b""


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


# -- NumPy: dtypes ---------------------------------------------------------------------------

# The type strings NumPy pickles a dtype with (`dtype.__reduce__`): a kind and an item size.
_TYPESTR = re.compile(r"[a-zA-Z]\d+")
_DTYPE_KINDS = "biufcSUV"  # no object 'O', no datetimes 'mM' (no project file holds one)
_ALIGNED_STRUCT = 0x80  # NPY_ALIGNED_STRUCT in a dtype's flags


def _refuse(construct: str, why: str) -> UnsafePickleError:
  return UnsafePickleError(f"refusing {construct}: {why}", construct.split("(")[0])


def _check_not_object(dtype: np.dtype, construct: str) -> None:
  if dtype.hasobject:
    raise _refuse(
      construct,
      f"{dtype!r} holds Python objects, whose items are pointers: only plain numbers, "
      "strings and their records may be unpickled",
    )


def _safe_dtype(obj, align=False, copy=True) -> np.dtype:
  """`numpy.dtype` as NumPy's pickles call it: a type string, built as a private copy."""
  construct = f"numpy.dtype({obj!r})"
  if not isinstance(obj, str) or not _TYPESTR.fullmatch(obj):
    raise _refuse(construct, "a dtype is unpickled from a NumPy type string such as 'f4' only")
  if align not in (False, True) or copy not in (False, True):  # Python 2 files: 0 and 1
    raise _refuse(construct, f"align={align!r}, copy={copy!r} are not booleans")
  try:
    dtype = np.dtype(obj, bool(align), True)  # a copy: a BUILD never reaches NumPy's shared ones
  except TypeError as e:
    raise _refuse(construct, f"not a NumPy type string ({e})") from None
  _check_not_object(dtype, construct)
  if dtype.kind not in _DTYPE_KINDS:
    raise _refuse(construct, f"kind {dtype.kind!r} (only {_DTYPE_KINDS} are plain data)")
  return dtype


def _strictly_equal(a, b) -> bool:
  """a == b with the same types all the way down (so a dtype is never matched by a string that
  compares equal to it: NumPy's C code takes a state's field entries as descriptors)."""
  if isinstance(a, np.dtype) or isinstance(b, np.dtype):
    return isinstance(a, np.dtype) and isinstance(b, np.dtype) and a == b
  if type(a) is not type(b):
    return False
  if isinstance(a, tuple):
    return len(a) == len(b) and all(_strictly_equal(x, y) for x, y in zip(a, b))
  if isinstance(a, dict):
    return a.keys() == b.keys() and all(_strictly_equal(a[k], b[k]) for k in a)
  return a == b


def _canonical_dtype(dtype: np.dtype, state: tuple) -> np.dtype:
  """The dtype NumPy builds for `dtype`'s type string and the state's described contents."""
  _, byteorder, subarray, names, fields, elsize, _, flags = state
  if dtype.kind != "V":
    return dtype.newbyteorder(byteorder)
  if subarray is not None:
    base, shape = subarray
    if not isinstance(base, np.dtype):
      raise TypeError(f"sub-array base {base!r} is not a dtype")
    return np.dtype((base, shape))
  if names is None:
    return dtype
  if not isinstance(names, tuple) or not isinstance(fields, dict) or not isinstance(elsize, int):
    raise TypeError("names, fields and item size are not a tuple, a dict and an int")
  entries = [fields[name] for name in names]
  spec = {
    "names": list(names),
    "formats": [entry[0] for entry in entries],
    "offsets": [entry[1] for entry in entries],
    "itemsize": elsize,
  }
  if any(len(entry) > 2 for entry in entries):
    spec["titles"] = [entry[2] if len(entry) > 2 else None for entry in entries]
  if not all(isinstance(f, np.dtype) for f in spec["formats"]):
    raise TypeError("a field's type is not a dtype")
  return np.dtype(spec, align=bool(isinstance(flags, int) and flags & _ALIGNED_STRUCT))


def _build_dtype(dtype: np.dtype, state) -> None:
  """BUILD of a dtype: only with the state NumPy builds itself for what it describes."""
  construct = f"numpy.dtype({dtype.str[1:]!r}) state"
  if not (isinstance(state, tuple) and len(state) == 8 and state[0] == 3):
    raise _refuse(construct, f"{state!r} is not a NumPy dtype state (version 3, 8 fields)")
  try:
    canonical = _canonical_dtype(dtype, state)
  except (TypeError, ValueError, KeyError, IndexError) as e:
    raise _refuse(construct, f"it describes no dtype NumPy builds ({e})") from None
  _check_not_object(canonical, construct)
  if canonical.itemsize != dtype.itemsize:
    raise _refuse(
      construct,
      f"it describes {canonical.itemsize}-byte items, the type string {dtype.itemsize}-byte ones",
    )
  expected = canonical.__reduce__()[2]
  if not _strictly_equal(expected, state):
    raise _refuse(
      construct,
      f"{state!r} differs from the state NumPy builds for that dtype, {expected!r} (an edited "
      "item size, alignment or flags would make NumPy misread memory)",
    )
  dtype.__setstate__(state)


# -- NumPy: arrays and scalars ---------------------------------------------------------------


class _NdarrayName:
  """What `numpy.ndarray` resolves to: the subtype `_reconstruct` names, never called."""

  def __new__(cls, *args, **kwargs):
    raise _refuse(
      "numpy.ndarray(...)",
      "calling it builds an array of uninitialised memory; arrays are unpickled from their bytes",
    )


def _nbytes(shape, dtype: np.dtype, construct: str) -> int:
  if not (isinstance(shape, tuple) and all(type(n) is int and n >= 0 for n in shape)):
    raise _refuse(construct, f"shape {shape!r} is not a tuple of non-negative ints")
  return math.prod(shape) * dtype.itemsize


def _byte_length(data, construct: str) -> int:
  if isinstance(data, str):  # a Python 2 str, read with latin1: one character per byte
    return len(data)
  if isinstance(data, (bytes, bytearray, pickle.PickleBuffer)):
    return memoryview(data).nbytes
  raise _refuse(construct, f"its data is a {type(data).__name__}, not bytes")


def _safe_reconstruct(subtype, shape, typecode):
  """`_reconstruct` as NumPy's pickles call it: an empty ndarray that a BUILD then fills."""
  construct = "numpy.core.multiarray._reconstruct"
  if subtype not in (_NdarrayName, np.ndarray):
    raise _refuse(construct, f"subtype {subtype!r} is not numpy.ndarray")
  if typecode not in (b"b", "b"):
    raise _refuse(construct, f"typecode {typecode!r} (NumPy's pickles pass b'b')")
  if not (isinstance(shape, tuple) and len(shape) >= 1 and 0 in shape):
    raise _refuse(construct, f"shape {shape!r}: only the empty placeholder (0,) holds no "
                  "uninitialised memory")  # fmt: skip
  return _multiarray._reconstruct(np.ndarray, shape, b"b")


def _safe_frombuffer(buf, dtype, shape, order):
  """`_frombuffer` (protocol 5 arrays): exactly shape x item size bytes of a plain dtype."""
  construct = "numpy.core.numeric._frombuffer"
  if not isinstance(dtype, np.dtype):
    raise _refuse(construct, f"dtype {dtype!r} is not a dtype")
  _check_not_object(dtype, construct)
  if order not in ("C", "F"):
    raise _refuse(construct, f"order {order!r}")
  need, have = _nbytes(shape, dtype, construct), _byte_length(buf, construct)
  if isinstance(buf, str) or need != have:
    raise _refuse(construct, f"{have} bytes of data for {need} (shape {shape}, dtype {dtype})")
  return _numeric._frombuffer(buf, dtype, shape, order)


def _safe_scalar(dtype, data=None):
  """`scalar(dtype, bytes)`: a NumPy scalar from exactly one item of a plain dtype."""
  construct = "numpy.core.multiarray.scalar"
  if not isinstance(dtype, np.dtype):
    raise _refuse(construct, f"dtype {dtype!r} is not a dtype")
  _check_not_object(dtype, construct)
  if data is None or _byte_length(data, construct) != dtype.itemsize:
    raise _refuse(construct, f"a {dtype} scalar needs {dtype.itemsize} bytes of data")
  return _multiarray.scalar(dtype, data)


def _build_array(array: np.ndarray, state) -> None:
  """BUILD of the `_reconstruct` placeholder: shape, plain dtype and exactly its bytes."""
  construct = "numpy.ndarray state"
  if type(array) is not np.ndarray:
    raise _refuse(construct, f"a BUILD of a {type(array).__name__}")
  if not isinstance(state, tuple) or len(state) not in (4, 5):
    raise _refuse(construct, f"{type(state).__name__} is not an ndarray state")
  shape, dtype, fortran, data = state[-4:]
  if not isinstance(dtype, np.dtype):
    raise _refuse(construct, f"dtype {dtype!r} is not a dtype")
  _check_not_object(dtype, construct)
  if not isinstance(fortran, bool) or isinstance(data, list):
    raise _refuse(construct, "not the bytes of a plain array")
  need, have = _nbytes(shape, dtype, construct), _byte_length(data, construct)
  if need != have:
    raise _refuse(construct, f"{have} bytes of data for {need} (shape {shape}, dtype {dtype})")
  array.__setstate__(state)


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
  **_pairs(_BUILTINS, "bytes", _empty_bytes),
  ("collections", "OrderedDict"): OrderedDict,
  ("_codecs", "encode"): _latin1_encode,
  **_pairs(("copyreg", "copy_reg"), "_reconstructor", _safe_reconstructor),
  ("numpy", "ndarray"): _NdarrayName,
  ("numpy", "dtype"): _safe_dtype,
  **_pairs(_NUMPY_MULTIARRAY, "_reconstruct", _safe_reconstruct),
  **_pairs(_NUMPY_MULTIARRAY, "scalar", _safe_scalar),
  **_pairs(_NUMPY_NUMERIC, "_frombuffer", _safe_frombuffer),
}


class SafeUnpickler(pickle._Unpickler):
  """An unpickler that resolves only `allowed` globals and checks every NumPy BUILD.

  Subclasses extend the allow-list by overriding `allowed` (a mapping (module, name) -> object)
  or `find_class`, falling back to `super().find_class`; the torch checkpoint importer does so for
  torch's tensor rebuild functions and storage types.
  """

  allowed: Mapping[tuple[str, str], Any] = ALLOWED_GLOBALS

  def __init__(self, file, **kwargs):
    super().__init__(file, **kwargs)
    self._built_dtypes: set[int] = set()

  def find_class(self, module: str, name: str) -> Any:
    found = self.allowed.get((module, name))
    if found is None:
      raise UnsafePickleError(
        f"refusing global '{module}.{name}': only plain data (builtin containers and scalars, "
        "NumPy arrays, dtypes and scalars) may be unpickled",
        f"{module}.{name}",
      )
    return found

  def load_build(self) -> None:
    """BUILD (set an object's state): checked for NumPy's dtypes, arrays and scalars."""
    inst = self.stack[-2]  # under its state
    if isinstance(inst, np.dtype):
      if id(inst) in self._built_dtypes:
        raise _refuse("numpy.dtype state", f"a second BUILD of dtype {inst}")
      state = self.stack.pop()
      _build_dtype(inst, state)
      self._built_dtypes.add(id(inst))
    elif isinstance(inst, np.ndarray):
      _build_array(inst, self.stack.pop())
    elif isinstance(inst, np.generic):
      raise _refuse("numpy scalar state", f"a BUILD of a {type(inst).__name__}")
    else:
      super().load_build()

  dispatch = {**pickle._Unpickler.dispatch, pickle.BUILD[0]: load_build}


def _loads(data: bytes, encoding: str, unpickler: Callable[..., pickle._Unpickler]) -> Any:
  return unpickler(io.BytesIO(data), encoding=encoding).load()


def read(
  source: str | os.PathLike | BinaryIO,
  *,
  what: str = "pickle",
  unpickler: Callable[..., pickle._Unpickler] = SafeUnpickler,
) -> Any:
  """Unpickles a file (a path or a binary file object) under the rules of `SafeUnpickler`.

  Args:
    source: the file; a file object is read to its end.
    what: what the file is, for messages ('label file', 'result file', ...).
    unpickler: a `SafeUnpickler` subclass with a wider allow-list.

  Returns:
    The unpickled object.

  Raises:
    OSError: the path cannot be opened (FileNotFoundError names it).
    UnsafePickleError: the file names a global outside the allow-list, or describes an object
      array, an edited dtype or an array without its bytes; nothing it names was run.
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
