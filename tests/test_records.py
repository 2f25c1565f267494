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
from sphere_jax.data.synthetic.dataset import generate
from sphere_jax.data.types import InstanceRecord


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  root = tmp_path_factory.mktemp("syn")
  generate(str(root), 6, 0, seed=3, workers=1)
  png = nocs.NocsTrainSource(str(root), "camera")
  out = root / "records"
  info = records.write_records(png, str(out), shard_size=4)  # several shards
  return png, records.RecordSource(str(out)), info


def test_record_samples_equal_png_samples_bit_for_bit(dataset):
  png, rec, info = dataset
  usable = [png[i] for i in range(len(png))]
  usable = [r for r in usable if r is not None]
  assert len(rec) == len(usable) == info["num_records"] and len(info["shards"]) > 1
  for j, original in enumerate(usable):
    for num_points in (64, 100_000):  # without and with replacement
      a = sample_lib.sample_instance(original, num_points, 32, np.random.default_rng(j))
      b = sample_lib.sample_instance(rec[j], num_points, 32, np.random.default_rng(j))
      assert (a is None) == (b is None)
      if a is not None:
        for name, x, y in zip(a._fields, a, b):
          np.testing.assert_array_equal(x, y, err_msg=f"{name} of record {j}")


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
  assert back.rgb.shape == (side[1] - side[0],) * 2 + (3,)
  assert back.source == rec.source and back.category == 4
  assert back.symmetric and not back.handle_visible
  for name in ("rotation", "translation", "size"):
    np.testing.assert_array_equal(getattr(back, name), getattr(rec, name))
  assert back.mask.sum() == rec.mask.sum()


def test_bad_bytes_and_missing_root_raise_clear_errors(tmp_path):
  with pytest.raises(ValueError, match="record 7 of X"):
    records.decode_instance(b"not a record", "record 7 of X")
  with pytest.raises(FileNotFoundError, match="records_info.json"):
    records.RecordSource(str(tmp_path))
