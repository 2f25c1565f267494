"""Per-instance record shards: a training sample that costs no image decoding.

Decoding four PNGs per sample (colour, depth, mask, and the label pickle) caps a data worker at
a few dozen samples/s. `write_records` does that decoding once and stores, per instance, only
what `sample.sample_window` reads: the square crop window of `sample.crop_window`, with

  rgb          (w, w, 3) uint8   the window's pixels (full resolution: the points are coloured,
                                 and the crop resized, from it at sample time exactly as before)
  mask_index   (P,) uint32       row-major flat indices of the instance's mask pixels in the window
  mask_depth   (P,) float32      their depth in metres (0 = invalid), as the reader produced it
  crop         (S, S, 3) uint8   the window resized to the writer's crop size S (cv2 INTER_LINEAR,
                                 as `sample_window` would: the same pixels); S = 0: none
  meta         (27,) float64     intrinsics shifted to the window (fx, fy, cx - cmin, cy - rmin),
                                 bbox in window coordinates, rotation (9), translation, size,
                                 category, symmetric, handle_visible, the window side w
  source       (L,) uint8        the image's file prefix (UTF-8), for error messages

Format 2 lays these out raw (a 32-byte header: b"SJR2", P, w, S, L; then meta, mask_index,
mask_depth, rgb, crop, source), read with `np.frombuffer` and no copy; format 1 (the shards of
earlier versions) is the same arrays in an `np.savez` archive, still read. Both are written with
grain's ArrayRecord (`array_record`, installed with grain), one file per `shard_size` instances,
format 2 uncompressed (`RECORD_OPTIONS`): brotli (ArrayRecord's default, format 1's) halves the
disk but its decompression was most of a record's read cost.

`RecordSource(root)[i]` is the instance as a `types.WindowInstance` (the window and its mask
pixels); `sample.sample_window` draws from it bit-for-bit the same `Sample` from the same
generator as `sample.sample_instance` on the PNG source's `InstanceRecord` (the window is the
whole crop window, the shifted intrinsics give the same back-projection, the pixels are those of
the original), without building the window's mask and depth images; `pipeline.make_train_dataset`
takes a `RecordSource` in place of a format reader, with no other change. Instances the reader
returns as None are not written.

Fingerprint. `records_info.json` holds the fingerprint of what made the shards (`fingerprint`):
sizes and modification times of the label, list and info files (*.pkl, *.txt, *.json) under the
source's folders, digested per folder, plus settings that change a record (dataset name, root,
depth choices, the synthetic generator's info file). Sampling settings (num_points, crop_size,
augmentation) are not in it: records hold the instance before sampling, so one set of shards
serves every sampling config (the stored crop serves its size; others resize the window).
`check_fingerprint` compares a folder's shards with the inputs as they are now and names what
changed; `sphere_jax.data.datasets.prepare` stops on a mismatch (never trains on stale shards,
never overwrites them).

Written with (the CLI lives in `sphere_jax.cli.build_records`, which knows the datasets):

  python -m sphere_jax.cli.build_records --config configs/synthetic.py --out data/synthetic_records
"""

import hashlib
import io
import json
import os
import struct
from typing import Any

import numpy as np

from sphere_jax.data import sample as sample_lib
from sphere_jax.data.types import InstanceRecord, WindowInstance

FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)
INFO_FILE = "records_info.json"
# (num_records,) int32: the image each record comes from (its `source` prefix), for the
# training draw "a random image, then a random instance in it" (`pipeline.image_groups`).
IMAGE_IDS_FILE = "image_ids.npy"
# group 1: random access per record; uncompressed: a read is a copy (see the module doc).
RECORD_OPTIONS = "group_size:1,uncompressed"
_META_SIZE = 27
_MAGIC = b"SJR2"
_HEADER = struct.Struct("<4sIIII12x")  # magic, P, w, S, len(source); 32 bytes


def _window_arrays(record: InstanceRecord | WindowInstance):
  """(rgb window, mask_index uint32, mask_depth float32, meta float64 (27,)) of an instance."""
  if isinstance(record, WindowInstance):  # already its window (a reader's fast path)
    side = record.rgb.shape[0]
    rgb, index, depth = record.rgb, record.mask_index, record.mask_depth
    intrinsics, bbox, rmin, cmin = record.intrinsics, record.bbox, 0, 0
  else:
    height, width = record.depth.shape
    rmin, rmax, cmin, cmax = sample_lib.crop_window(record.bbox, height, width)
    side = rmax - rmin
    mask = np.asarray(record.mask[rmin:rmax, cmin:cmax], bool).reshape(-1)
    index = np.flatnonzero(mask)
    depth = np.asarray(record.depth[rmin:rmax, cmin:cmax], np.float32).reshape(-1)[index]
    rgb, intrinsics, bbox = record.rgb[rmin:rmax, cmin:cmax], record.intrinsics, record.bbox
  fx, fy, cx, cy = (float(c) for c in intrinsics)
  y1, x1, y2, x2 = (int(v) for v in bbox)
  meta = np.concatenate(
    [
      [fx, fy, cx - cmin, cy - rmin, y1 - rmin, x1 - cmin, y2 - rmin, x2 - cmin],
      np.asarray(record.rotation, np.float64).reshape(9),
      np.asarray(record.translation, np.float64).reshape(3),
      np.asarray(record.size, np.float64).reshape(3),
      [record.category, bool(record.symmetric), bool(record.handle_visible), side],
    ]
  )
  index = np.asarray(index, np.uint32)
  return np.ascontiguousarray(rgb, np.uint8), index, np.asarray(depth, np.float32), meta


def encode_instance(record: InstanceRecord | WindowInstance, crop_size: int = 0) -> bytes:
  """One instance -> the bytes of its format-2 record (see the module doc).

  crop_size: also store the window resized to crop_size x crop_size (0: not).
  """
  rgb, index, depth, meta = _window_arrays(record)
  crop = b""
  if crop_size:
    import cv2

    size = (int(crop_size), int(crop_size))
    crop = cv2.resize(rgb, size, interpolation=cv2.INTER_LINEAR).tobytes()
  source = str(record.source).encode()
  header = _HEADER.pack(_MAGIC, index.size, rgb.shape[0], int(crop_size), len(source))
  parts = (header, meta.tobytes(), index.tobytes(), depth.tobytes(), rgb.tobytes(), crop, source)
  return b"".join(parts)


def _decode_v2(data: bytes, where: str):
  _, count, side, crop_side, name_length = _HEADER.unpack_from(data)
  layout = ((np.float64, _META_SIZE), (np.uint32, count), (np.float32, count),
            (np.uint8, 3 * side * side), (np.uint8, 3 * crop_side * crop_side))  # fmt: skip
  arrays, offset = [], _HEADER.size
  for dtype, n in layout:
    arrays.append(np.frombuffer(data, dtype, n, offset))  # views: no copy
    offset += n * np.dtype(dtype).itemsize
  if offset + name_length != len(data):
    raise ValueError(f"{where}: {len(data)} bytes, but the header says {offset + name_length}")
  meta, index, depth, rgb, crop = arrays
  crop = crop.reshape(crop_side, crop_side, 3) if crop_side else None
  return rgb.reshape(side, side, 3), index, depth, meta, crop, bytes(data[offset:]).decode()


def _decode_v1(data: bytes):
  with np.load(io.BytesIO(data), allow_pickle=False) as z:
    rgb, index, depth, meta, source = (
      z[k] for k in ("rgb", "mask_index", "mask_depth", "meta", "source")
    )
  return rgb, index, depth, meta, None, bytes(source).decode()


def decode_instance(data: bytes, where: str = "<record>") -> WindowInstance:
  """The bytes of a record (format 2 or 1) -> its `WindowInstance`.

  Raises:
    ValueError: naming `where`, for bytes that are no sphere_jax instance record.
  """
  try:
    if bytes(data[:4]) == _MAGIC:
      rgb, index, depth, meta, crop, source = _decode_v2(data, where)
    else:
      rgb, index, depth, meta, crop, source = _decode_v1(data)
  except Exception as e:
    raise ValueError(f"{where}: not a sphere_jax instance record ({e!r})") from e
  side = int(meta[26]) if meta.shape == (_META_SIZE,) else -1
  if meta.shape != (_META_SIZE,) or index.shape != depth.shape or rgb.shape != (side, side, 3):
    raise ValueError(
      f"{where}: bad record (meta {meta.shape}, {index.shape} vs {depth.shape}, rgb {rgb.shape})"
    )
  return WindowInstance(
    source=source,
    rgb=rgb,
    mask_index=index.astype(np.int64),
    mask_depth=depth,
    crop=crop,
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
  source: Any,
  out: str,
  *,
  shard_size: int = 2000,
  limit: int | None = None,
  progress=None,
  fingerprint: dict | None = None,
  crop_size: int = 0,
) -> dict:
  """Writes every usable instance of `source` (`__len__`, `__getitem__ -> InstanceRecord|None`).

  Args:
    source: a record source, e.g. `formats.nocs.NocsTrainSource`.
    out: the output folder (created); it gets the shards and `records_info.json`.
    shard_size: instances per ArrayRecord file.
    limit: write only the first `limit` instances of `source` (benchmarks, tests).
    progress: optional callable(done, total).
    fingerprint: `fingerprint(...)` of the inputs, stored in records_info.json.
    crop_size: also store each window resized to this side (the config's `model.crop_size`:
      its samples skip the resize); 0: the windows alone.

  Returns:
    The contents of records_info.json.
  """
  from array_record.python.array_record_module import ArrayRecordWriter

  if shard_size < 1:
    raise ValueError(f"write_records: shard_size={shard_size} must be >= 1")
  total = len(source) if limit is None else min(limit, len(source))
  encoded, skipped, images = [], 0, []
  for i in range(total):
    record = source[i]
    if record is None:
      skipped += 1
    else:
      encoded.append(encode_instance(record, crop_size))
      images.append(str(record.source))
    if progress is not None:
      progress(i + 1, total)
  if not encoded:
    raise ValueError(f"write_records: no usable instance in the first {total} of {source!r}")
  os.makedirs(out, exist_ok=True)
  _remove_old_shards(out)
  num_shards = -(-len(encoded) // shard_size)
  paths = _shard_paths(out, num_shards)
  for k, path in enumerate(paths):
    writer = ArrayRecordWriter(path, RECORD_OPTIONS)
    for data in encoded[k * shard_size : (k + 1) * shard_size]:
      writer.write(data)
    writer.close()
  info = {
    "format_version": FORMAT_VERSION,
    "num_records": len(encoded),
    "skipped": skipped,
    "shards": [os.path.basename(p) for p in paths],
    "source": f"{type(source).__name__}({getattr(source, 'root', '')!s})",
    "fingerprint": fingerprint,
    "image_ids": IMAGE_IDS_FILE,
    "crop_size": int(crop_size),
    "options": RECORD_OPTIONS,
  }
  _, first, image_ids = np.unique(np.asarray(images), return_index=True, return_inverse=True)
  rank = np.argsort(np.argsort(first, kind="stable"))  # images numbered in order of appearance
  np.save(os.path.join(out, IMAGE_IDS_FILE), rank[image_ids.reshape(-1)].astype(np.int32))
  tmp = os.path.join(out, INFO_FILE + ".tmp")
  with open(tmp, "w") as f:
    json.dump(info, f, indent=1)
  os.replace(tmp, os.path.join(out, INFO_FILE))  # written last: the shards are complete
  return info


def _remove_old_shards(out: str) -> None:
  """Before a rewrite: the info file first (no reader trusts a half-rewritten folder)."""
  info_path = os.path.join(out, INFO_FILE)
  if not os.path.exists(info_path):
    return
  with open(info_path) as f:
    old = json.load(f)
  os.remove(info_path)
  for name in old.get("shards", []):
    path = os.path.join(out, os.path.basename(name))
    if os.path.exists(path):
      os.remove(path)


# Files whose size and time enter the fingerprint: labels, list files, info files.
FINGERPRINT_SUFFIXES = (".pkl", ".txt", ".json")


def fingerprint(folders: list[str], settings: dict, *, exclude: tuple[str, ...] = ()) -> dict:
  """What made a set of shards: per-folder digests of the inputs' sizes and times, `settings`.

  Args:
    folders: source folders to walk (e.g. `<root>/camera`); every file ending in
      FINGERPRINT_SUFFIXES below them enters as (name, size, mtime in ns).
    settings: JSON values that change a record (dataset name, root, depth choices, ...).
    exclude: folders not to walk (the record folder itself, when it lies inside a root).

  Returns:
    {"settings": settings, "files": {folder: [file count, sha256 of the listing]}}.
  """
  skip = {os.path.abspath(e) for e in exclude}
  files = {}
  for top in folders:
    top = os.path.abspath(top)
    if not os.path.isdir(top):
      files[top] = [0, "missing"]
      continue
    for folder, dirs, names in os.walk(top):
      dirs[:] = sorted(d for d in dirs if os.path.join(folder, d) not in skip)
      lines = []
      for name in sorted(names):
        if name.endswith(FINGERPRINT_SUFFIXES):
          st = os.stat(os.path.join(folder, name))
          lines.append(f"{name}\t{st.st_size}\t{st.st_mtime_ns}\n")
      if lines:
        files[folder] = [len(lines), hashlib.sha256("".join(lines).encode()).hexdigest()]
  return {"settings": settings, "files": files}


def fingerprint_changes(saved: dict | None, now: dict) -> list[str]:
  """What differs between a stored fingerprint and the inputs now, one line each."""
  if not saved:
    return ["the shards were written without a fingerprint (by an older version)"]
  changes = []
  old_settings, new_settings = saved.get("settings", {}), now.get("settings", {})
  for key in sorted(set(old_settings) | set(new_settings)):
    if old_settings.get(key) != new_settings.get(key):
      changes.append(f"{key}: {old_settings.get(key)!r} -> {new_settings.get(key)!r}")
  old_files, new_files = saved.get("files", {}), now.get("files", {})
  for folder in sorted(set(old_files) | set(new_files)):
    old, new = old_files.get(folder), new_files.get(folder)
    if old is None:
      changes.append(f"{folder}: label/list files that were not there before ({new[0]})")
    elif new is None:
      changes.append(f"{folder}: its label/list files are gone")
    elif old != new:
      changes.append(
        f"{folder}: label/list files changed (sizes or times; {old[0]} files then, {new[0]} now)"
      )
  return changes


def check_fingerprint(root: str, now: dict) -> None:
  """ValueError naming every changed input if the shards in `root` were made from others."""
  info_path = os.path.join(root, INFO_FILE)
  with open(info_path) as f:
    saved = json.load(f).get("fingerprint")
  changes = fingerprint_changes(saved, now)
  if changes:
    lines = "".join(f"\n  {c}" for c in changes)
    raise ValueError(
      f"the record shards in {root} were written from other inputs than the config's:{lines}\n"
      f"training on them would use the old data. Delete {root} (it is rewritten on the next "
      "run), or set --config.data.records to another folder."
    )


class RecordSource:
  """Random access to the instances `write_records` wrote; items are `WindowInstance`s.

  Picklable (grain workers re-open the shards), so it goes wherever a format reader goes:
  `pipeline.make_train_dataset([RecordSource(root)], ...)`.
  """

  def __init__(self, root: str):
    self.root = os.path.abspath(root)
    info_path = os.path.join(self.root, INFO_FILE)
    if not os.path.isfile(info_path):
      raise FileNotFoundError(
        f"{info_path} not found: write the records with "
        "`python -m sphere_jax.cli.build_records`"
      )
    with open(info_path) as f:
      self.info = json.load(f)
    if self.info.get("format_version") not in READ_VERSIONS:
      raise ValueError(
        f"{info_path}: format_version {self.info.get('format_version')} is not one this "
        f"version reads ({', '.join(map(str, READ_VERSIONS))}): delete the folder (train.py "
        "rewrites it) or rewrite it with `python -m sphere_jax.cli.build_records`"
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

  @property
  def image_ids(self) -> np.ndarray | None:
    """(len,) int32 image of each record; None for shards written before it was stored."""
    if "image_ids" not in self.info:
      return None
    return np.load(os.path.join(self.root, self.info["image_ids"]), allow_pickle=False)

  def __getitem__(self, index: int) -> WindowInstance:
    index = int(index)
    if not 0 <= index < len(self):
      raise IndexError(f"record index {index} out of range [0, {len(self)}) in {self.root}")
    return decode_instance(self._data_source()[index], f"record {index} of {self.root}")
