"""Tests of sphere_jax.data.records: the record path samples exactly what the PNG path samples.

The oracle is the PNG reader itself (formats.nocs.NocsTrainSource + sample.sample_instance),
an independent path that decodes the images; the records must reproduce its samples bit for bit
from the same generator.
"""

import pickle

import numpy as np
import pytest

from sphere_jax.data import pipeline, records
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.formats import nocs
from sphere_jax.data.types import InstanceRecord
from sphere_jax.synthetic.dataset import generate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  root = tmp_path_factory.mktemp("syn")
  generate(str(root), 6, 0, seed=3, workers=1)
  png = nocs.NocsTrainSource(str(root), "camera")
  out = root / "records"
  info = records.write_records(png, str(out), shard_size=4, crop_size=32)  # several shards
  return png, records.RecordSource(str(out)), info


def _assert_same(a, b, what):
  assert (a is None) == (b is None), what
  if a is not None:
    for name, x, y in zip(a._fields, a, b):
      np.testing.assert_array_equal(x, y, err_msg=f"{name} of {what}")
      assert x.dtype == y.dtype, f"{name} of {what}"


def test_record_samples_equal_png_samples_bit_for_bit(dataset):
  png, rec, info = dataset
  usable = [png[i] for i in range(len(png))]
  usable = [r for r in usable if r is not None]
  assert len(rec) == len(usable) == info["num_records"] and len(info["shards"]) > 1
  assert info["crop_size"] == 32 and rec[0].crop.shape == (32, 32, 3)
  for j, original in enumerate(usable):
    window = rec[j]
    for num_points in (64, 100_000):  # without and with replacement
      for crop_size in (32, 24):  # the stored crop, and a resize of the window
        a = sample_lib.sample_instance(original, num_points, crop_size, np.random.default_rng(j))
        b = sample_lib.sample_record(window, num_points, crop_size, np.random.default_rng(j))
        _assert_same(a, b, f"record {j}")
    # the general path on the window's image gives the same sample too
    c = sample_lib.sample_instance(window.to_instance_record(), 64, 24, np.random.default_rng(j))
    _assert_same(sample_lib.sample_instance(original, 64, 24, np.random.default_rng(j)), c, j)


def test_format_1_records_of_earlier_versions_read_the_same(dataset):
  """Format 1 was an np.savez archive of the same arrays (no stored crop); it still reads."""
  import io

  png, rec, _ = dataset
  original = next(r for r in (png[i] for i in range(len(png))) if r is not None)
  window = rec[0]
  buf = io.BytesIO()
  meta = np.concatenate(
    [window.intrinsics, window.bbox, window.rotation.reshape(9).astype(np.float64),
     window.translation, window.size,
     [window.category, window.symmetric, window.handle_visible, window.rgb.shape[0]]]
  )  # fmt: skip
  np.savez(buf, rgb=window.rgb, mask_index=window.mask_index.astype(np.uint32),
           mask_depth=window.mask_depth, meta=meta,
           source=np.frombuffer(window.source.encode(), np.uint8))  # fmt: skip
  old = records.decode_instance(buf.getvalue())
  assert old.crop is None
  for n in (64, 100_000):
    a = sample_lib.sample_instance(original, n, 32, np.random.default_rng(5))
    _assert_same(a, sample_lib.sample_record(old, n, 32, np.random.default_rng(5)), "format 1")


def test_source_pickles_and_feeds_make_train_dataset(dataset):
  _, rec, _ = dataset
  clone = pickle.loads(pickle.dumps(rec))
  np.testing.assert_array_equal(clone[1].rgb, rec[1].rgb)
  ds = pipeline.make_train_dataset(
    [clone], num_points=50, crop_size=32, batch_size=3, seed=0, num_workers=0
  )
  batch = next(iter(ds))
  assert batch.points.shape == (3, 50, 3) and batch.image.shape == (3, 32, 32, 3)


def _record(**changes) -> InstanceRecord:
  h, w = 60, 80
  depth = np.zeros((h, w), np.float32)
  depth[20:30, 30:50] = 0.7
  base = InstanceRecord(
    source="synthetic/0",
    rgb=np.arange(h * w * 3, dtype=np.uint8).reshape(h, w, 3),
    depth=depth,
    mask=depth > 0,
    intrinsics=np.array([577.5, 577.5, 39.5, 29.5], np.float32),
    bbox=np.array([20, 30, 30, 50], np.int32),
    category=4,
    rotation=np.eye(3, dtype=np.float32)[[1, 0, 2]],
    translation=np.array([0.1, -0.2, 0.7], np.float32),
    size=np.array([0.1, 0.2, 0.3], np.float32),
    symmetric=True,
    handle_visible=False,
  )
  return base._replace(**changes)


def test_encode_decode_keeps_targets_and_window():
  rec = _record()
  back = records.decode_instance(records.encode_instance(rec))
  side = sample_lib.crop_window(rec.bbox, 60, 80)
  assert back.rgb.shape == (side[1] - side[0],) * 2 + (3,) and back.crop is None
  assert back.source == rec.source and back.category == 4
  assert back.symmetric and not back.handle_visible
  for name in ("rotation", "translation", "size"):
    np.testing.assert_array_equal(getattr(back, name), getattr(rec, name))
  assert back.mask_index.size == rec.mask.sum()
  again = back.to_instance_record()
  assert again.mask.sum() == rec.mask.sum() and again.depth.shape == again.mask.shape
  # a window re-encoded is the same record
  assert records.encode_instance(back, 16) == records.encode_instance(rec, 16)
  with pytest.raises(ValueError, match="record 3 of Y"):  # truncated bytes
    records.decode_instance(records.encode_instance(rec)[:-5], "record 3 of Y")


def test_bad_bytes_and_missing_root_raise_clear_errors(tmp_path):
  with pytest.raises(ValueError, match="record 7 of X"):
    records.decode_instance(b"not a record", "record 7 of X")
  with pytest.raises(FileNotFoundError, match="records_info.json"):
    records.RecordSource(str(tmp_path))


def _config_file(path, root) -> str:
  """A --config file for the fixture's synthetic set (6 train images, no test images, seed 3)."""
  with open(path, "w") as f:
    f.write(
      "from sphere_jax.config import default_config\n\n\n"
      "def get_config():\n"
      "  c = default_config()\n"
      f"  c.data.root = {str(root)!r}\n"
      "  c.data.synthetic.num_train, c.data.synthetic.num_test, c.data.synthetic.seed = 6, 0, 3\n"
      "  return c\n"
    )
  return str(path)


def test_readme_recipe_then_fingerprint_stops_stale_shards(dataset, tmp_path):
  import os
  import shutil
  import subprocess
  import sys

  from sphere_jax.config import load_config_file
  from sphere_jax.data import datasets

  png, _, info = dataset
  root = png.root
  config_file = _config_file(tmp_path / "cfg.py", root)
  out = str(tmp_path / "shards")
  # The recipe as the README writes it: the shards go into DIR itself ...
  done = subprocess.run(
    [sys.executable, "-m", "sphere_jax.cli.build_records", "--config", config_file, "--out", out],
    capture_output=True, text=True, timeout=300,
  )  # fmt: skip
  assert done.returncode == 0, done.stderr
  assert os.path.isfile(os.path.join(out, records.INFO_FILE))
  # ... and --config.data.records=DIR uses them as they are.
  config = load_config_file(config_file)
  config.data.records = out
  stamp = os.stat(os.path.join(out, records.INFO_FILE)).st_mtime_ns
  datasets.prepare(config)
  assert os.stat(os.path.join(out, records.INFO_FILE)).st_mtime_ns == stamp  # not rewritten
  (source,), _ = datasets.train_sources(config)
  assert source.root == os.path.abspath(out) and len(source) == info["num_records"]

  # A fixed label file (its time and size change): the run stops, naming its folder.
  label = os.path.join(root, "camera", "train", "00000", "0000_label.pkl")
  st = os.stat(label)
  os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
  folder = os.path.dirname(label)
  with pytest.raises(ValueError, match=rf"{folder}: label/list files changed"):
    datasets.prepare(config)
  os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns))
  datasets.prepare(config)

  # Another root holding a copy (same files, same times): the root is named.
  other = str(tmp_path / "other_root")
  shutil.copytree(root, other, ignore=shutil.ignore_patterns("records"))
  config.data.root = other
  with pytest.raises(ValueError, match=rf"data.root: '{root}' -> '{other}'"):
    datasets.prepare(config)


def test_shards_without_a_fingerprint_are_refused(dataset, tmp_path):
  from sphere_jax.config import load_config_file
  from sphere_jax.data import datasets

  png, rec, _ = dataset  # the fixture's shards were written with fingerprint=None
  config = load_config_file(_config_file(tmp_path / "cfg.py", png.root))
  config.data.records = rec.root
  with pytest.raises(ValueError, match="written without a fingerprint"):
    datasets.prepare(config)


def test_records_module_imports_no_dataset_code():
  import subprocess
  import sys

  code = "import sys, sphere_jax.data.records; print('sphere_jax.data.datasets' in sys.modules)"
  done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
  assert done.stdout.strip() == "False", done.stderr
  assert not hasattr(records, "record_sources") and not hasattr(records, "main")


def test_build_records_takes_config_overrides(dataset, tmp_path, capsys):
  import json
  import os

  from sphere_jax.cli import build_records

  png, _, _ = dataset
  elsewhere = str(tmp_path / "not_generated")  # the file's root; the override must win
  config_file = _config_file(tmp_path / "cfg.py", elsewhere)
  out = str(tmp_path / "shards")
  argv = ["--config", config_file, f"--config.data.root={png.root}", "--out", out]
  assert build_records.main([*argv, "--limit=3", "--shard_size=2"]) == 0
  assert not os.path.exists(elsewhere)  # the file's root was never generated nor read
  with open(os.path.join(out, records.INFO_FILE)) as f:
    info = json.load(f)
  assert info["num_records"] == 3 and len(info["shards"]) == 2
  assert png.root in json.dumps(info["fingerprint"])
  assert "wrote 3 records" in capsys.readouterr().out
  # An override of a field the schema lacks is a one-line flag error, before any work.
  assert build_records.main([*argv, "--config.data.rooot=x"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("error: ") and "rooot" in err[0]
