"""Tests of sphere_jax/io/atomic_write.py: a failed write leaves the old file and no leftovers."""

import errno
import json
import os

import pytest

from sphere_jax.io import atomic_write


def test_write_atomic_keeps_the_old_file_when_writing_fails(tmp_path):
  path = str(tmp_path / "a.json")
  atomic_write.write_bytes(path, b"old")

  def fails(tmp):
    with open(tmp, "wb") as f:
      f.write(b"half")
    raise OSError("disk full")

  with pytest.raises(OSError, match="disk full"):
    atomic_write.write_atomic(path, fails)
  assert open(path, "rb").read() == b"old" and os.listdir(tmp_path) == ["a.json"]


def test_write_json_and_text_create_the_folder_and_replace_whole_files(tmp_path):
  path = str(tmp_path / "new" / "plan.json")
  assert atomic_write.write_json(path, {"a": [1, 2]}) == path
  assert open(path).read() == '{\n "a": [\n  1,\n  2\n ]\n}\n'
  atomic_write.write_text(path, "short")
  assert open(path).read() == "short" and os.listdir(tmp_path / "new") == ["plan.json"]
  with pytest.raises(ValueError):  # NaN refused where asked, the old file kept
    atomic_write.write_json(path, {"x": float("nan")}, allow_nan=False)
  assert open(path).read() == "short"
  assert json.loads(atomic_write.write_json(path, []) and open(path).read()) == []


def test_a_full_disk_error_names_the_file_it_was_writing(tmp_path):
  """write() on a full disk raises ENOSPC with no file name; the error names the target."""
  target = str(tmp_path / "results" / "results_0000.pkl")

  def full_disk(tmp):
    open(tmp, "wb").close()
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

  with pytest.raises(OSError) as e:
    atomic_write.write_atomic(target, full_disk)
  assert str(e.value) == f"[Errno 28] No space left on device: '{target}'"
  assert e.value.errno == errno.ENOSPC and not os.listdir(tmp_path / "results")
  # An error that already names another file keeps it; a subclass stays itself.
  other = PermissionError(errno.EACCES, "Permission denied", "/elsewhere")
  assert atomic_write.named(other, target) is other
  renamed = atomic_write.named(PermissionError(errno.EACCES, "denied"), target)
  assert type(renamed) is PermissionError and renamed.filename == target
