"""Memory-safety payloads for tests/test_safe_pickle.py, and the child process that reads them.

Each payload uses only globals the restricted unpickler allows (NumPy's dtype, `_reconstruct`,
`_frombuffer`, `scalar`, `ndarray`) to describe memory NumPy would misread: a dtype whose BUILD
state was edited (object flags cleared or set, an item size, offset or alignment changed, a
string where a field's descriptor goes), an object array or scalar, an array without its bytes.
`GROUPS` maps a group name to {payload name: (object to pickle, the construct the refusal must
name, lowest protocol)}; `write_group` pickles each at every protocol from that one to 5.

  python tests/pickle_payloads.py DIR     # reads every DIR/*.pkl with safe_pickle.read

prints one JSON line per file, {"file", "outcome": refused | loaded | unreadable, "construct",
"message"} (a "try" line before each, so a crash names the file it died on), and touches
nothing it loads beyond `repr`, which is where a misread pointer kills a process.
"""

import json
import os
import pickle
import sys

import numpy as np
from numpy._core import multiarray, numeric

I8, F8 = np.dtype("<i8"), np.dtype("<f8")


class Reduce:
  """Pickles as `fn(*args)`, then BUILD `state` when one is given."""

  def __init__(self, fn, args, state=None):
    self.fn, self.args, self.state = fn, args, state

  def __reduce__(self):
    return (self.fn, self.args) if self.state is None else (self.fn, self.args, self.state)


class Raw:
  """A payload no pickler writes: its bytes, by protocol."""

  def __init__(self, **by_protocol: bytes):
    self.by_protocol = {int(p[1:]): data for p, data in by_protocol.items()}


def dtype(typestr: str, state, copy=True) -> Reduce:
  """numpy.dtype(typestr, False, copy) with the BUILD state `state`."""
  return Reduce(np.dtype, (typestr, False, copy), state)


def from_buffer(data: bytes, descr, shape) -> Reduce:
  return Reduce(numeric._frombuffer, (data, descr, shape, "C"))


def rebuilt(shape, descr, data) -> Reduce:
  """NumPy's protocol 0-4 array: _reconstruct(ndarray, (0,), b'b') then BUILD its state."""
  return Reduce(multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, shape, descr, False, data))


# A record {a: int64, b: object} with its object flags (27 for NumPy) cleared: an array of it
# filled from the file's bytes holds the pointer 0x4141414141414141.
OBJECT_RECORD = np.dtype([("a", "<i8"), ("b", "O")])
OBJECT_FIELDS = dict(OBJECT_RECORD.fields)
OBJECT_FLAGS_CLEARED = dtype("V16", (3, "|", None, ("a", "b"), OBJECT_FIELDS, 16, 1, 0))
# A plain record {a, b: int64} whose state claims object items (the flags of OBJECT_RECORD).
PLAIN_FIELDS = {"a": (I8, 0), "b": (I8, 8)}
OBJECT_FLAGS_SET = dtype("V16", (3, "|", None, ("a", "b"), PLAIN_FIELDS, 16, 1, 27))

DTYPE_EDITS = {
  "flags_cleared_frombuffer": (from_buffer(b"A" * 16, OBJECT_FLAGS_CLEARED, (1,)),
                               "numpy.dtype('O8')", 0),
  "flags_cleared_reconstruct": (rebuilt((1,), OBJECT_FLAGS_CLEARED, b"A" * 16),
                                "numpy.dtype('O8')", 0),
  "flags_cleared_scalar": (Reduce(multiarray.scalar, (OBJECT_FLAGS_CLEARED, b"A" * 16)),
                           "numpy.dtype('O8')", 0),
  "flags_set_on_plain_record": (from_buffer(b"A" * 16, OBJECT_FLAGS_SET, (1,)),
                                "numpy.dtype('V16') state", 0),
  "subarray_itemsize_edited": (
    from_buffer(b"A" * 8, dtype("V8", (3, "|", (F8, (100,)), None, None, 8, 8, 0)), (1,)),
    "numpy.dtype('V8') state", 0),
  "field_offset_past_the_item": (
    from_buffer(b"A" * 8, dtype("V8", (3, "|", None, ("a",), {"a": (F8, 4096)}, 8, 1, 0)), (1,)),
    "numpy.dtype('V8') state", 0),
  "string_for_a_field_dtype": (
    from_buffer(b"A" * 8, dtype("V8", (3, "|", None, ("a",), {"a": ("<f8", 0)}, 8, 1, 0)), (1,)),
    "numpy.dtype('V8') state", 0),
  "alignment_edited": (
    from_buffer(b"A" * 16, dtype("V16", (3, "|", None, ("a", "b"), PLAIN_FIELDS, 16, 4096, 16)),
                (1,)),
    "numpy.dtype('V16') state", 0),
  "itemsize_edited_on_a_string": (
    from_buffer(b"A" * 4, dtype("U1", (3, "<", None, None, None, 4096, 4, 8)), (1,)),
    "numpy.dtype('U1') state", 0),
  "state_version_4": (Reduce(np.dtype, ("f8", False, True), (4, "<", None, None, None, -1, -1, 0,
                                                             None)), "numpy.dtype('f8') state", 0),
  "second_build_of_one_dtype": (Raw(p0=b"cnumpy\ndtype\n(Vf8\nI00\nI01\ntR(I3\nV<\nNNNI-1\nI-1\n"
                                      b"I0\ntb(I3\nV>\nNNNI-1\nI-1\nI0\ntb."),
                                "numpy.dtype state", 0),
  "datetime_dtype": (Reduce(np.dtype, ("M8", False, True)), "numpy.dtype('M8')", 0),
  "dict_spec_with_an_object": (Reduce(np.dtype, ({"names": ["a"], "formats": ["O"]}, False, True)),
                               "numpy.dtype({", 0),
  "nested_in_a_result": ({"gt_class_ids": np.array([1]), "extra": [{"deep": (
    from_buffer(b"A" * 16, OBJECT_FLAGS_SET, (1,)),)}]}, "numpy.dtype('V16') state", 0),
}  # fmt: skip

OBJECTS = {
  "object_array": (np.array(["a", 1, None], object), "numpy.dtype('O8')", 0),
  "object_array_in_a_result": ({"pred_scores": np.array([0.5, None], object)},
                               "numpy.dtype('O8')", 0),
  "object_record": (np.zeros(2, [("a", "f4"), ("b", "O")]), "numpy.dtype('O8')", 0),
  "object_subarray": (np.zeros(1, [("a", "O", (2,))]), "numpy.dtype('O8')", 0),
  "object_scalar_from_bytes": (Reduce(multiarray.scalar, (np.dtype("O"), b"A" * 8)),
                               "numpy.dtype('O8')", 0),
  "object_array_model_list": ({"model_list": np.array(["mug_1", "can_2"], object)},
                              "numpy.dtype('O8')", 0),
}  # fmt: skip

UNINITIALISED = {
  "reconstruct_without_build": (Reduce(multiarray._reconstruct, (np.ndarray, (4096,), b"b")),
                                "numpy.core.multiarray._reconstruct", 0),
  "ndarray_called": (Reduce(np.ndarray, ((4096,),)), "numpy.ndarray(...)", 0),
  "ndarray_newobj": (Raw(p2=b"\x80\x02cnumpy\nndarray\nM\x00\x10\x85\x85\x81.",
                         p4=b"\x80\x04\x8c\x05numpy\x8c\x07ndarray\x93M\x00\x10\x85\x85\x81."),
                     "numpy.ndarray(...)", 2),
  "frombuffer_short": (from_buffer(b"A" * 8, F8, (1000,)), "numpy.core.numeric._frombuffer", 0),
  "negative_shape": (from_buffer(b"A" * 8, F8, (-1, -1)), "shape (-1, -1) is not a tuple", 0),
  "not_a_type_string": (Reduce(np.dtype, ("q9", False, True)), "not a NumPy type string", 0),
  "build_short": (rebuilt((1000,), F8, b"A" * 8), "numpy.ndarray state", 0),
  "build_object_list": (rebuilt((2,), F8, [1.0, 2.0]), "numpy.ndarray state", 0),
  "scalar_short": (Reduce(multiarray.scalar, (F8, b"A")), "numpy.core.multiarray.scalar", 0),
  "scalar_build": (Reduce(multiarray.scalar, (F8, b"A" * 8), {"x": 1}), "numpy scalar state", 0),
}  # fmt: skip

GROUPS = {"dtype_edits": DTYPE_EDITS, "objects": OBJECTS, "uninitialised": UNINITIALISED}


def write_group(group: str, folder: str) -> dict[str, str]:
  """Writes `<payload>_p<protocol>.pkl` for every payload of `group`; {file name: construct}."""
  expected = {}
  for name, (obj, construct, lowest) in GROUPS[group].items():
    protocols = range(lowest, pickle.HIGHEST_PROTOCOL + 1)
    if isinstance(obj, Raw):
      protocols = sorted(obj.by_protocol)
    for protocol in protocols:
      file_name = f"{name}_p{protocol}.pkl"
      with open(os.path.join(folder, file_name), "wb") as f:
        if isinstance(obj, Raw):
          f.write(obj.by_protocol[protocol])
        else:
          pickle.dump(obj, f, protocol=protocol)
      expected[file_name] = construct
  return expected


def main(folder: str) -> None:
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  from sphere_jax.io import safe_pickle

  for name in sorted(os.listdir(folder)):
    print(json.dumps({"try": name}), flush=True)
    report = {"file": name}
    try:
      loaded = safe_pickle.read(os.path.join(folder, name), what="payload")
      report.update(outcome="loaded", message=repr(loaded)[:300])  # a misread pointer dies here
    except safe_pickle.UnsafePickleError as e:
      report.update(outcome="refused", construct=e.global_name, message=str(e))
    except safe_pickle.PickleReadError as e:
      report.update(outcome="unreadable", message=str(e))
    print(json.dumps(report), flush=True)
  print(json.dumps({"float32": np.dtype("f4").str, "done": True}), flush=True)


if __name__ == "__main__":
  main(sys.argv[1])
