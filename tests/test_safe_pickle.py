"""Tests of sphere_jax/io/safe_pickle.py: plain data loads, code never runs, no pointer is read.

Every code payload's `__reduce__` would create a marker file if it ran; each test checks the
marker is absent afterwards, so a refusal that came only after the call would fail. The
memory-safety payloads (tests/pickle_payloads.py) run in a child process, so a crash (a pointer
read from the file) fails the test instead of killing the suite.
"""

import builtins
import collections
import functools
import io
import json
import operator
import os
import pickle
import re
import signal
import struct
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from sphere_jax.data.formats import nocs
from sphere_jax.eval import results_io
from sphere_jax.io import safe_pickle
from sphere_jax.io import torch_pth as tc

PROTOCOLS = range(pickle.HIGHEST_PROTOCOL + 1)  # 0..5


class _System:
  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return (os.system, (f"touch {self.marker}",))


class _Write:
  """A payload that writes the marker through a builtin, no shell."""

  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _result_dict(payload=None):
  """A valid NOCS result dict (1 GT, 1 prediction); `payload` hidden in a nested list."""
  rt = np.eye(4)
  rt[:3, 3] = (0.0, 0.0, 1.0)
  result = {
    "image_path": "data/real/test/scene_1/0000",
    "gt_class_ids": np.array([1]),
    "gt_RTs": rt[None],
    "gt_scales": np.full((1, 3), 0.2),
    "gt_handle_visibility": np.ones(1, np.int64),
    "pred_class_ids": np.array([1]),
    "pred_scores": np.array([0.9], np.float32),
    "pred_RTs": rt[None],
    "pred_scales": np.full((1, 3), 0.2),
    "pred_bboxes": np.array([[1, 2, 30, 40]], np.int32),
  }
  if payload is not None:
    result["extra"] = [1, {"deep": (payload,)}]
  return result


@pytest.mark.parametrize("protocol", PROTOCOLS)
@pytest.mark.parametrize("payload", [_System, _Write])
@pytest.mark.parametrize("where", ["top", "nested"])
def test_payloads_are_refused_with_the_file_named_and_never_run(tmp_path, protocol, payload, where):
  marker = tmp_path / "pwned"
  obj = payload(marker) if where == "top" else _result_dict(payload(marker))
  path = tmp_path / "results_0.pkl"
  path.write_bytes(pickle.dumps(obj, protocol=protocol))
  # Protocols 0-2 spell `builtins` as Python 2's `__builtin__`.
  refused = "posix.system" if payload is _System else "(builtins|__builtin__).exec"
  with pytest.raises(safe_pickle.UnsafePickleError, match=rf"results_0\.pkl: .*'{refused}'") as e:
    safe_pickle.read(path, what="result file")
  assert re.fullmatch(refused, e.value.global_name)
  assert not marker.exists()


def test_every_reader_refuses_a_payload_and_names_the_file(tmp_path):
  """The result folder reader, the label reader and the segmentation-results reader."""
  marker = tmp_path / "pwned"
  (tmp_path / "res").mkdir()
  (tmp_path / "res" / "a.pkl").write_bytes(pickle.dumps(_result_dict(_System(marker))))
  with pytest.raises(ValueError, match=r"res/a\.pkl: result file: refusing global 'posix.system'"):
    results_io.load_results(str(tmp_path / "res"))
  label = tmp_path / "0000_label.pkl"
  label.write_bytes(pickle.dumps({"class_ids": [1], "instance_ids": _System(marker)}))
  with pytest.raises(ValueError, match=r"0000_label\.pkl: label file: refusing global"):
    nocs.read_label(str(label))
  seg = tmp_path / "segmentation_results" / "REAL275"
  seg.mkdir(parents=True)
  (seg / "results_x.pkl").write_bytes(pickle.dumps(_result_dict(_System(marker)), protocol=0))
  with pytest.raises(ValueError, match=r"results_x\.pkl: results file: refusing global"):
    nocs.NocsTestSource(str(tmp_path), "REAL275")[0]
  assert not marker.exists()


def test_codecs_encode_only_spells_latin1_bytes():
  # Protocol 2 bytes are `_codecs.encode(text, 'latin1')`; another codec is not plain data.
  assert safe_pickle.read(io.BytesIO(pickle.dumps(b"\x00\xff", protocol=2))) == b"\x00\xff"
  crafted = b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x05\x00\x00\x00rot13\x86R."
  assert pickle.loads(crafted) == "nop"  # what an unrestricted unpickler does
  with pytest.raises(safe_pickle.UnsafePickleError, match="codec 'rot13'"):
    safe_pickle.read(io.BytesIO(crafted))


def test_reconstructor_only_builds_allowed_types():
  # Python 2 protocol 0: copy_reg._reconstructor(cls, base, state).
  ok = b"ccopy_reg\n_reconstructor\n(ccollections\nOrderedDict\nc__builtin__\ndict\n(dp0\ntR."
  assert safe_pickle.read(io.BytesIO(ok)) == collections.OrderedDict()
  # An allowed class, but a base that is not: refused, not built.
  bad = b"ccopy_reg\n_reconstructor\n(c__builtin__\nset\ncnumpy\nndarray\n(ltR."
  with pytest.raises(safe_pickle.UnsafePickleError, match="copyreg._reconstructor"):
    safe_pickle.read(io.BytesIO(bad))


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_real_formats_load_unchanged(tmp_path, protocol):
  """A result dict, a label dict, a segmentation dict with masks, containers and NumPy scalars."""
  label = {
    "class_ids": [1, 6],
    "bboxes": np.array([[1, 2, 3, 4], [5, 6, 7, 8]], np.int32),
    "scales": np.array([0.2, 0.3], np.float32),
    "rotations": np.stack([np.eye(3)] * 2).astype(np.float32),
    "model_list": ["bottle_1", "mug_2"],
  }
  segmentation = {
    **_result_dict(),
    "pred_masks": np.zeros((4, 5, 1), bool),
    "note": {"set": {1, 2}, "frozen": frozenset("ab"), "bytes": b"\x00\xff", "ba": bytearray(b"x")},
    "scalars": [np.float32(0.5), np.int64(-3), np.bool_(True), 1 + 2j, None],
    "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
    "record": np.zeros(2, [("a", "<f4"), ("b", ">i2")]),
    "aligned": np.ones(2, np.dtype([("a", "u1"), ("b", "<f8")], align=True)),
    "titled": np.ones(1, np.dtype({"names": ["a"], "formats": ["<f4"], "titles": ["A"]})),
    "nested": np.ones(2, [("p", [("x", ">f8"), ("y", "<i4", (2,))]), ("s", "S3"), ("u", "<U2")]),
    "subarray": np.arange(6.0).astype(np.dtype(("<f4", (3,)))),
    "big_endian": np.arange(3, dtype=">f8"),
    "zero_d": np.array(2.5),
    "empty": np.zeros((0, 3), np.float32),
    "complex": np.array([1 + 2j], np.complex64),
    "strings": np.array(["mug", "bowl"]),
    "void": np.zeros(2, "V3"),
    "ordered": collections.OrderedDict(a=1),
  }
  for obj in (_result_dict(), label, segmentation):
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    got = safe_pickle.read(path)
    assert pickle.dumps(got, protocol=4) == pickle.dumps(pickle.loads(path.read_bytes()), 4)
    assert type(got) is type(obj) and got.keys() == obj.keys()


def _py2_str(s: bytes) -> bytes:
  return b"U" + bytes([len(s)]) + s  # SHORT_BINSTRING: a Python 2 str


def _py2_array(values) -> bytes:
  """A float32 array the way Python 2 NumPy pickles it (protocol 2, data as a str)."""
  raw = np.asarray(values, "<f4").tobytes()
  return (
    b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85"
    + _py2_str(b"b")
    + b"\x87R(K\x01K%c\x85cnumpy\ndtype\n" % len(values)
    + _py2_str(b"f4")
    + b"K\x00K\x01\x87R(K\x03"
    + _py2_str(b"<")
    + b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89T"
    + struct.pack("<I", len(raw))
    + raw
    + b"tb"
  )


def test_python2_numpy_pickle_loads_with_latin1(tmp_path):
  # scales = [1, -0, 2.5e-3] float32: the data holds bytes >= 0x80, so ASCII decoding fails.
  data = (
    b"\x80\x02}("
    + _py2_str(b"scales")
    + _py2_array([1.0, -0.0, 2.5e-3])
    + _py2_str(b"model_list")
    + b"]"
    + _py2_str(b"mug\xe9")
    + b"au."
  )
  with pytest.raises(UnicodeDecodeError):
    pickle.loads(data)
  path = tmp_path / "py2_label.pkl"
  path.write_bytes(data)
  got = safe_pickle.read(path)
  assert got["model_list"] == ["mug\u00e9"]
  assert got["scales"].dtype == np.float32
  np.testing.assert_array_equal(got["scales"], np.float32([1.0, -0.0, 2.5e-3]))
  assert np.signbit(got["scales"][1])


def test_corrupt_and_missing_files_are_named(tmp_path):
  path = tmp_path / "cut.pkl"
  path.write_bytes(pickle.dumps(_result_dict())[:-20])
  with pytest.raises(safe_pickle.PickleReadError, match=r"cut\.pkl: cannot unpickle label file"):
    safe_pickle.read(path, what="label file")
  with pytest.raises(FileNotFoundError, match="nowhere.pkl"):
    safe_pickle.read(tmp_path / "nowhere.pkl")
  # A persistent id (torch's storage records) has no meaning in a plain data file.
  with pytest.raises(safe_pickle.PickleReadError, match=r"persistent"):
    safe_pickle.read(io.BytesIO(b"\x80\x02X\x01\x00\x00\x00aQ."))


def test_the_pth_importer_uses_the_shared_allow_list(tmp_path):
  # The torch unpickler extends the shared one: its `_codecs.encode` is the latin1-only wrapper.
  assert issubclass(tc._RestrictedUnpickler, safe_pickle.SafeUnpickler)
  crafted = (
    b"\x80\x02}X\x01\x00\x00\x00wc_codecs\nencode\nX\x01\x00\x00\x00aX\x05\x00\x00\x00rot13\x86Rs."
  )
  path = tmp_path / "codec.pth"
  with zipfile.ZipFile(path, "w") as z:
    z.writestr("codec/data.pkl", crafted)
  with pytest.raises(
    tc.CheckpointError, match=r"codec\.pth: refusing global '_codecs.encode' with codec"
  ):
    tc.read_torch_state_dict(path)


# -- the allow-list, pinned ------------------------------------------------------------------

_BOTH = lambda modules, name: {(m, name) for m in modules}  # noqa: E731
PINNED_GLOBALS = {
  *_BOTH(("builtins", "__builtin__"), "set"),
  *_BOTH(("builtins", "__builtin__"), "frozenset"),
  *_BOTH(("builtins", "__builtin__"), "bytearray"),
  *_BOTH(("builtins", "__builtin__"), "complex"),
  *_BOTH(("builtins", "__builtin__"), "object"),
  *_BOTH(("builtins", "__builtin__"), "dict"),
  *_BOTH(("builtins", "__builtin__"), "list"),
  *_BOTH(("builtins", "__builtin__"), "tuple"),
  *_BOTH(("builtins", "__builtin__"), "bytes"),
  ("collections", "OrderedDict"),
  ("_codecs", "encode"),
  *_BOTH(("copyreg", "copy_reg"), "_reconstructor"),
  ("numpy", "ndarray"),
  ("numpy", "dtype"),
  *_BOTH(("numpy.core.multiarray", "numpy._core.multiarray"), "_reconstruct"),
  *_BOTH(("numpy.core.multiarray", "numpy._core.multiarray"), "scalar"),
  *_BOTH(("numpy.core.numeric", "numpy._core.numeric"), "_frombuffer"),
}


def test_the_allow_list_is_exactly_the_documented_one():
  """A global added to the list (eval, getattr, ...) fails here: the list is pinned, not sampled."""
  assert set(safe_pickle.ALLOWED_GLOBALS) == PINNED_GLOBALS
  torch_extra = {("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter")}
  assert set(tc._RestrictedUnpickler.allowed) == PINNED_GLOBALS | torch_extra
  # NumPy's globals resolve to the checked stand-ins, never to NumPy's own functions.
  from numpy._core import multiarray, numeric

  resolved = set(map(id, safe_pickle.ALLOWED_GLOBALS.values()))
  for raw in (np.dtype, np.ndarray, multiarray._reconstruct, multiarray.scalar):
    assert id(raw) not in resolved
  for raw in (numeric._frombuffer,):
    assert id(raw) not in resolved


class _Call:
  def __init__(self, fn, *args):
    self.fn, self.args = fn, args

  def __reduce__(self):
    return self.fn, self.args


def _dangerous(marker):
  """(payload, the global it names) for callables that run code or reach attributes."""
  touch = f"open({str(marker)!r}, 'w').write('x')"
  import subprocess as sp

  return [
    (_Call(eval, touch), "eval"),
    (_Call(exec, touch), "exec"),
    (_Call(compile, touch, "x", "exec"), "compile"),
    (_Call(builtins.getattr, collections.OrderedDict(), "__class__"), "getattr"),
    (_Call(builtins.__import__, "os"), "__import__"),
    (_Call(sp.Popen, ["touch", str(marker)]), "Popen"),
    (_Call(os.system, f"touch {marker}"), "system"),
    (_Call(functools.partial, eval, touch), "partial"),
    (_Call(operator.attrgetter, "system"), "attrgetter"),
    (_Call(operator.methodcaller, "system", "x"), "methodcaller"),
    (_Call(pickle.loads, pickle.dumps(1)), "loads"),
    (_Call(np.load, str(marker)), "load"),
    (_Call(np.frombuffer, b"\x00" * 8), "frombuffer"),
    (_Call(builtins.open, str(marker), "w"), "open"),
    (_Call(type, "X", (), {}), "type"),
  ]


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_code_reaching_globals_are_refused_before_they_run(tmp_path, protocol):
  marker = tmp_path / "pwned"
  for payload, name in _dangerous(marker):
    path = tmp_path / f"{name}.pkl"
    path.write_bytes(pickle.dumps({"gt_class_ids": [1], "x": [payload]}, protocol=protocol))
    refused = rf"{name}\.pkl: .*refusing global"
    with pytest.raises(safe_pickle.UnsafePickleError, match=refused) as e:
      safe_pickle.read(path)
    assert e.value.global_name.endswith("." + name), (name, e.value.global_name)
  assert not marker.exists()


# -- memory safety: payloads in a child process ----------------------------------------------

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pickle_payloads  # noqa: E402  (tests/, beside this file)

_CHILD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "pickle_payloads.py")


def _run_child(folder) -> list[dict]:
  """Reads every payload of `folder` in a child; fails naming the payload it crashed on."""
  done = subprocess.run([sys.executable, _CHILD, str(folder)], capture_output=True, text=True,
                        timeout=120)  # fmt: skip
  lines = [json.loads(line) for line in done.stdout.splitlines()]
  tried = [line["try"] for line in lines if "try" in line]
  assert done.returncode == 0, (
    f"the reader died (status {done.returncode}) on payload {tried[-1] if tried else '?'}: "
    f"{done.stderr[-2000:]}"
  )
  assert lines[-1] == {"float32": "<f4", "done": True}  # NumPy's shared descriptors untouched
  return [line for line in lines if "file" in line]


@pytest.mark.parametrize("group", sorted(pickle_payloads.GROUPS))
def test_memory_unsafe_payloads_are_refused_naming_the_construct(tmp_path, group):
  expected = pickle_payloads.write_group(group, str(tmp_path))
  reports = {r["file"]: r for r in _run_child(tmp_path)}
  assert reports.keys() == expected.keys()
  for name, construct in expected.items():
    report = reports[name]
    assert report["outcome"] == "refused", report
    assert report["message"].startswith(f"{tmp_path / name}: payload: refusing "), report
    assert construct in report["message"], (construct, report)


def test_a_flags_cleared_payload_does_crash_an_unrestricted_unpickler(tmp_path):
  """The oracle for the payloads above: with `pickle.load`, printing the array kills the process
  (the object pointer it holds is 0x4141414141414141, from the file)."""
  path = tmp_path / "payload.pkl"
  obj = pickle_payloads.DTYPE_EDITS["flags_cleared_frombuffer"][0]
  path.write_bytes(pickle.dumps(obj, protocol=2))
  code = f"import pickle; a = pickle.load(open({str(path)!r}, 'rb')); print(repr(a))"
  done = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
  assert done.returncode == -signal.SIGSEGV, done


def test_bytes_is_only_the_empty_bytes_of_old_protocols():
  assert safe_pickle.read(io.BytesIO(pickle.dumps(b"", protocol=2))) == b""
  crafted = b"\x80\x02c__builtin__\nbytes\nJ\x00\x00\x00\x40\x85R."  # bytes(2**30): 1 GiB
  with pytest.raises(safe_pickle.UnsafePickleError, match=r"'builtins.bytes' with arguments"):
    safe_pickle.read(io.BytesIO(crafted))
