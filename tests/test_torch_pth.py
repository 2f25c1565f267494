"""Tests for sphere_jax.io.torch_pth: the torch-free .pth state-dict reader.

Oracles are files written by real torch (tests/fixtures/make_dinov2_fixture.py): tensors.pth
with tensors.npz (torch's own .numpy() of the same tensors), and the reduced DINOv2 state dict.
"""

import os
import pathlib
import pickle
import zipfile

import ml_dtypes
import numpy as np
import pytest

from sphere_jax.io import torch_pth as tc

FIXTURES = pathlib.Path(__file__).parent / "fixtures" / "dinov2"
PTH = FIXTURES / "vit_tiny.pth"


def test_reader_returns_torchs_exact_arrays():
  got = tc.read_torch_state_dict(FIXTURES / "tensors.pth")
  want = np.load(FIXTURES / "tensors.npz")
  assert list(got) == list(want.keys())  # OrderedDict order kept
  expected_dtypes = {
    "half": np.float16,
    "bfloat16": ml_dtypes.bfloat16,
    "int64": np.int64,
    "int32": np.int32,
    "uint8": np.uint8,
    "bool": np.bool_,
    "shared_a": np.float64,
    "shared_b": np.float64,
  }
  for key, value in got.items():
    assert value.dtype == np.dtype(expected_dtypes.get(key, np.float32)), key
    assert value.shape == want[key].shape, key
    # Exact: strides, storage offsets and shared storages must all be honoured.
    np.testing.assert_array_equal(value.astype(want[key].dtype), want[key], err_msg=key)
    assert value.flags.c_contiguous and value.flags.writeable


def _rewrite_zip(src, dst, edit):
  with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
    for item in zin.infolist():
      data = edit(item.filename, zin.read(item.filename))
      if data is not None:
        zout.writestr(item, data)


def test_truncated_storage_is_reported(tmp_path):
  bad = tmp_path / "truncated.pth"
  _rewrite_zip(PTH, bad, lambda name, data: data[:-4] if name.endswith("/data/3") else data)
  with pytest.raises(tc.CheckpointError, match=r"truncated\.pth: storage record .*data/3' holds"):
    tc.read_torch_state_dict(bad)


def test_missing_storage_is_reported(tmp_path):
  bad = tmp_path / "missing.pth"
  _rewrite_zip(PTH, bad, lambda name, data: None if name.endswith("/data/0") else data)
  with pytest.raises(
    tc.CheckpointError, match=r"missing\.pth: storage record .*data/0' is missing"
  ):
    tc.read_torch_state_dict(bad)


class _Exploit:
  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return (os.system, (f"touch {self.marker}",))


def test_foreign_pickled_globals_are_refused_and_never_run(tmp_path):
  marker = tmp_path / "pwned"
  bad = tmp_path / "evil.pth"
  with zipfile.ZipFile(bad, "w") as z:
    z.writestr("evil/data.pkl", pickle.dumps({"w": _Exploit(marker)}, protocol=2))
  with pytest.raises(tc.CheckpointError, match=r"evil\.pth: refusing global '(posix|os)\.system'"):
    tc.read_torch_state_dict(bad)
  assert not marker.exists()


def test_non_tensor_entries_are_refused(tmp_path):
  bad = tmp_path / "nested.pth"
  with zipfile.ZipFile(bad, "w") as z:
    z.writestr("nested/data.pkl", pickle.dumps({"model": {"a": 1}}, protocol=2))
  with pytest.raises(tc.CheckpointError, match="entry 'model' is a dict, expected a tensor"):
    tc.read_torch_state_dict(bad)
