"""Per-instance record shards: a training sample that costs no image decoding (issue 6).

Decoding four PNGs per sample (colour, depth, mask, and the label pickle) caps a data worker at
a few dozen samples/s. `write_records` does that decoding once and stores, per instance, only
what `sample.sample_instance` reads: the square crop window of `sample.crop_window`, with

  rgb          (w, w, 3) uint8   the window's pixels (full resolution: the crop is resized, and the
                                 points coloured, from it at sample time exactly as before)
  mask_index   (P,) uint32       row-major flat indices of the instance's mask pixels in the window
  mask_depth   (P,) float32      their depth in metres (0 = invalid), as the reader produced it
  meta         (27,) float64     intrinsics shifted to the window (fx, fy, cx - cmin, cy - rmin),
                                 bbox in window coordinates, rotation (9), translation, size,
                                 category, symmetric, handle_visible, the window side w
  source       (L,) uint8        the image's file prefix (UTF-8), for error messages

serialised with `np.savez` (uncompressed, no pickles) and written with grain's ArrayRecord
(`array_record`, installed with grain), one file per `shard_size` instances.

`RecordSource(root)[i]` rebuilds the instance as an `InstanceRecord` of the window alone (image
size w x w, zero depth off the mask). `sample.crop_window` of that record is the whole image, the
shifted intrinsics give the same back-projection, and the pixels are those of the original, so
`sample_instance` draws bit-for-bit the same `Sample` from the same generator as on the PNG
source; `pipeline.make_train_dataset` takes a `RecordSource` in place of a format reader, with
no other change. Instances the reader returns as None are not written.

  python -m sphere_jax.data.records --config configs/synthetic.py --out data/synthetic_records
  python -m sphere_jax.data.records --root data/synthetic --out DIR      (CAMERA-layout root)
"""

import argparse
import io
import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from sphere_jax.config import load_config_file
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.types import InstanceRecord

FORMAT_VERSION = 1
INFO_FILE = "records_info.json"
_META_SIZE = 27


def encode_instance(record: InstanceRecord) -> bytes:
  """One instance -> the bytes of its record (the crop window and targets, see module doc)."""
  height, width = record.depth.shape
  rmin, rmax, cmin, cmax = sample_lib.crop_window(record.bbox, height, width)
  side = rmax - rmin
  mask = np.asarray(record.mask[rmin:rmax, cmin:cmax], bool).reshape(-1)
  index = np.flatnonzero(mask).astype(np.uint32)
  depth = np.asarray(record.depth[rmin:rmax, cmin:cmax], np.float32).reshape(-1)[index]
  fx, fy, cx, cy = (float(c) for c in record.intrinsics)
  y1, x1, y2, x2 = (int(v) for v in record.bbox)
  meta = np.concatenate(
    [
      [fx, fy, cx - cmin, cy - rmin, y1 - rmin, x1 - cmin, y2 - rmin, x2 - cmin],
      np.asarray(record.rotation, np.float64).reshape(9),
      np.asarray(record.translation, np.float64).reshape(3),
      np.asarray(record.size, np.float64).reshape(3),
      [record.category, bool(record.symmetric), bool(record.handle_visible), side],
    ]
  )
  buf = io.BytesIO()
  np.savez(
    buf,
    rgb=np.ascontiguousarray(record.rgb[rmin:rmax, cmin:cmax]),
    mask_index=index,
    mask_depth=depth,
    meta=meta,
    source=np.frombuffer(str(record.source).encode(), np.uint8),
  )
  return buf.getvalue()


def decode_instance(data: bytes, where: str = "<record>") -> InstanceRecord:
  """The bytes of a record -> the window's `InstanceRecord` (raises ValueError naming `where`)."""
  try:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
      rgb, index, depth, meta, source = (
        z[k] for k in ("rgb", "mask_index", "mask_depth", "meta", "source")
      )
  except Exception as e:
    raise ValueError(f"{where}: not a sphere_jax instance record ({e!r})") from e
  if meta.shape != (_META_SIZE,) or index.shape != depth.shape:
    raise ValueError(f"{where}: bad record (meta {meta.shape}, {index.shape} vs {depth.shape})")
  side = int(meta[26])
  mask = np.zeros(side * side, bool)
  mask[index] = True
  full_depth = np.zeros(side * side, np.float32)
  full_depth[index] = depth
  return InstanceRecord(
    source=bytes(source).decode(),
    rgb=rgb,
    depth=full_depth.reshape(side, side),
    mask=mask.reshape(side, side),
    intrinsics=meta[0:4].copy(),  # float64: keeps cx - cmin exact for the back-projection
    bbox=meta[4:8].astype(np.int32),
    category=int(meta[23]),
    rotation=meta[8:17].reshape(3, 3).astype(np.float32),
    translation=meta[17:20].astype(np.float32),
    size=meta[20:23].astype(np.float32),
    symmetric=bool(meta[24]),
    handle_visible=bool(meta[25]),
  )


def _shard_paths(root: str, num_shards: int) -> list[str]:
  return [
    os.path.join(root, f"records-{i:05d}-of-{num_shards:05d}.array_record")
    for i in range(num_shards)
  ]


def write_records(
  source: Any, out: str, *, shard_size: int = 2000, limit: int | None = None, progress=None
) -> dict:
  """Writes every usable instance of `source` (`__len__`, `__getitem__ -> InstanceRecord|None`).

  Args:
    source: a record source, e.g. `formats.nocs.NocsTrainSource`.
    out: the output folder (created); it gets the shards and `records_info.json`.
    shard_size: instances per ArrayRecord file.
    limit: write only the first `limit` instances of `source` (benchmarks, tests).
    progress: optional callable(done, total).

  Returns:
    The contents of records_info.json.
  """
  from array_record.python.array_record_module import ArrayRecordWriter

  if shard_size < 1:
    raise ValueError(f"write_records: shard_size={shard_size} must be >= 1")
  total = len(source) if limit is None else min(limit, len(source))
  encoded, skipped = [], 0
  for i in range(total):
    record = source[i]
    if record is None:
      skipped += 1
    else:
      encoded.append(encode_instance(record))
    if progress is not None:
      progress(i + 1, total)
  if not encoded:
    raise ValueError(f"write_records: no usable instance in the first {total} of {source!r}")
  os.makedirs(out, exist_ok=True)
  num_shards = -(-len(encoded) // shard_size)
  paths = _shard_paths(out, num_shards)
  for k, path in enumerate(paths):
    writer = ArrayRecordWriter(path, "group_size:1")  # group 1: random access per record
    for data in encoded[k * shard_size : (k + 1) * shard_size]:
      writer.write(data)
    writer.close()
  info = {
    "format_version": FORMAT_VERSION,
    "num_records": len(encoded),
    "skipped": skipped,
    "shards": [os.path.basename(p) for p in paths],
    "source": f"{type(source).__name__}({getattr(source, 'root', '')!s})",
  }
  with open(os.path.join(out, INFO_FILE), "w") as f:
    json.dump(info, f, indent=1)
  return info


class RecordSource:
  """Random access to the instances `write_records` wrote; items are window `InstanceRecord`s.

  Picklable (grain workers re-open the shards), so it goes wherever a format reader goes:
  `pipeline.make_train_dataset([RecordSource(root)], ...)`.
  """

  def __init__(self, root: str):
    self.root = os.path.abspath(root)
    info_path = os.path.join(self.root, INFO_FILE)
    if not os.path.isfile(info_path):
      raise FileNotFoundError(
        f"{info_path} not found: write the records with `python -m sphere_jax.data.records`"
      )
    with open(info_path) as f:
      self.info = json.load(f)
    if self.info.get("format_version") != FORMAT_VERSION:
      raise ValueError(
        f"{info_path}: format_version {self.info.get('format_version')} != {FORMAT_VERSION}"
      )
    self._paths = [os.path.join(self.root, s) for s in self.info["shards"]]
    self._reader = None

  def _data_source(self):
    if self._reader is None:  # opened lazily: once per process
      import grain

      self._reader = grain.sources.ArrayRecordDataSource(self._paths)
    return self._reader

  def __getstate__(self):
    return {**self.__dict__, "_reader": None}

  def __len__(self) -> int:
    return int(self.info["num_records"])

  def __getitem__(self, index: int) -> InstanceRecord:
    index = int(index)
    if not 0 <= index < len(self):
      raise IndexError(f"record index {index} out of range [0, {len(self)}) in {self.root}")
    return decode_instance(self._data_source()[index], f"record {index} of {self.root}")


def record_sources(roots: Sequence[str]) -> list[RecordSource]:
  return [RecordSource(r) for r in roots]


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(prog="python -m sphere_jax.data.records", description=__doc__)
  group = parser.add_mutually_exclusive_group(required=True)
  group.add_argument("--config", help="a config file: records of each of its training sources")
  group.add_argument("--root", help="a CAMERA-layout root (camera/train_list.txt)")
  parser.add_argument("--out", required=True, help="output folder (one subfolder per source)")
  parser.add_argument("--shard-size", type=int, default=2000)
  parser.add_argument("--limit", type=int, default=None, help="first N instances per source")
  args = parser.parse_args(argv)

  from sphere_jax.data import datasets
  from sphere_jax.data.formats import nocs

  if args.config:
    config = load_config_file(args.config)
    datasets.prepare(config)
    sources, _ = datasets.train_sources(config)
  else:
    sources = [nocs.NocsTrainSource(args.root, "camera")]
  for k, source in enumerate(sources):
    out = os.path.join(args.out, f"{k}_{getattr(source, 'source', 'train')}")
    start = time.time()

    def progress(done, total, start=start, out=out):
      if done == total or done % 200 == 0:
        rate = done / max(time.time() - start, 1e-9)
        print(f"\r{out}: {done}/{total} instances, {rate:.0f}/s", end="", file=sys.stderr)

    info = write_records(
      source, out, shard_size=args.shard_size, limit=args.limit, progress=progress
    )
    print(f"\nwrote {info['num_records']} records ({info['skipped']} skipped) to {out}")


if __name__ == "__main__":
  main()
