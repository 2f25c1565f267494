"""grain input pipelines: training (shuffle, mix, sample, augment, batch, shard) and evaluation.

A source is anything with `__len__` and `__getitem__(i) -> InstanceRecord | WindowInstance`
that pickles (grain workers are spawned processes): a format reader such as
`formats.nocs.NocsTrainSource`, record shards (`records.RecordSource`), or a plain list.

Training, per process:

    per source k: range(images)[shard_index::shard_count] -> shuffle -> repeat   (indices only)
    MapDataset.mix(weights)   deterministic interleave, e.g. CAMERA:REAL 3:1 (VI-Net's 75 % / 25 %
                              synthetic/real per epoch, AG-Pose's 30 + 10 per batch)
    random_map: a random instance of image i -> source[j] -> sample_instance -> augment_train
    batch(B, drop_remainder)  -> types.Batch
    to_iter_dataset -> mp_prefetch(num_workers) -> skip bookkeeping in the main process

- The draw: every epoch visits each image once, in random order, and takes one instance of it at
  random (`draw='image'`), as JiehongLin/VI-Net `provider/dataset.py` and Leeiieeo/AG-Pose
  `provider/nocs_dataset.py` do (`reset` draws image indices; `__getitem__` takes
  `np.random.randint(0, num_instance)`): an instance of an image with few instances is drawn
  more often than one of a crowded image. `draw='instance'` visits every instance once per epoch
  instead. A source tells the image of each record through `image_ids` (the NOCS and HouseCat6D
  readers, record shards); a plain list of records is grouped by `InstanceRecord.source`.

- Determinism: every random draw comes from grain's per-position generator (seeded by `seed` and
  the shard) and batching happens before the worker split, so batch b is the same for any
  `num_workers`.
- Skips: an instance with 16 or fewer valid pixels (or one its reader returns as None) is
  replaced by a random instance of the next image of the same source (the next instance with
  `draw='instance'`), deterministically; the skip counts travel with the batch and are added to
  `skip_counter` in the main process.
- Not here: the rotation branch's normalisation noise and the t/s net's scale and shift
  (`config.augment.translation`, `.scale`, `.ts_scale`, `.ts_shift`): the train step draws them.
- Sharding: each process takes a disjoint slice of every source, so a global epoch is split
  across processes; feed each process's batch to `jax.make_array_from_process_local_data`.
- Checkpointing: `iter(ds)` gives a grain `DatasetIterator`; save its position with
  `ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it))` and restore it into a fresh
  iterator of the same dataset with `grain.checkpoint.CheckpointRestore(it)`. The state of a
  multi-worker iterator holds one entry per worker: restore with the same `num_workers`.
"""

from collections.abc import Sequence
from typing import Any, NamedTuple

import grain
import ml_collections
import numpy as np

from sphere_jax.config import default_config
from sphere_jax.data import augment as augment_lib
from sphere_jax.data import eval_sampling
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.skips import SkipLog
from sphere_jax.data.types import Batch, InstanceRecord, Sample, stack

# How many consecutive unusable instances a training element may skip before giving up.
MAX_RESAMPLE = 64


class DataError(RuntimeError):
  """Reading or sampling one record failed; the message names the source file or index."""


class EvalBatch(NamedTuple):
  """A fixed-shape evaluation batch with the bookkeeping the padding needs."""

  batch: Batch
  valid: np.ndarray  # (B,) bool: a usable instance (False: padding, or skipped by the > 16 rule)
  index: np.ndarray  # (B,) int64 position of the instance in the source; -1 for padding


def _describe(source: Any) -> str:
  root = getattr(source, "root", None)
  name = type(source).__name__
  return f"{name}(root={str(root)!r})" if root is not None else name


def _read(source: Any, index: int) -> InstanceRecord | None:
  try:
    return source[index]
  except Exception as e:  # a reader error: name what we know, keep the original as cause
    where = f"record {index} of {_describe(source)}"
    prefix = getattr(source, "prefix", None)  # NocsTrainSource names an index's file prefix
    if callable(prefix):
      try:
        where += f" ({prefix(index)})"
      except Exception:  # the original error is the one to report
        pass
    raise DataError(f"reading {where} failed: {e!r}") from e


def _derive_seed(*ints: int) -> int:
  """A 32-bit seed from several integers (grain seeds must lie in [0, 2**32))."""
  return int(np.random.SeedSequence([int(i) for i in ints]).generate_state(1)[0])


DRAW_MODES = ("image", "instance")


def image_groups(source: Any) -> np.ndarray:
  """(len(source),) int64 image of each record, numbered 0..images-1 in order of appearance.

  From the source's `image_ids` (NOCS / HouseCat6D readers, record shards); a list or tuple of
  `InstanceRecord`s is grouped by `.source` (the image's file prefix; a None entry is an image
  of its own).

  Raises:
    DataError: naming the source, when it cannot tell (e.g. record shards written before they
      stored it).
  """
  ids = getattr(source, "image_ids", None)
  if ids is None and isinstance(source, (list, tuple)):
    ids = [f"\0{i}" if r is None else str(r.source) for i, r in enumerate(source)]
  if ids is None:
    raise DataError(
      f"{_describe(source)} does not say which image each record comes from (no `image_ids`; "
      "record shards written by an older version): delete the shards (train.py rewrites "
      "them), or draw uniformly over instances with --config.data.draw=instance"
    )
  ids = np.asarray(ids).reshape(-1)
  if len(ids) != len(source):
    raise DataError(f"{_describe(source)}: {len(ids)} image ids for {len(source)} records")
  # Numbered in order of first appearance, so that "the next image" (the replacement of an
  # unusable one) is the next in the source's own order.
  _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
  rank = np.empty(len(first), np.int64)
  rank[np.argsort(first, kind="stable")] = np.arange(len(first))
  return rank[inverse.reshape(-1)]


class _ImageIndex:
  """The instances of each image of one source (CSR): a random instance of image i. Picklable."""

  def __init__(self, image_of: np.ndarray):
    self.order = np.argsort(image_of, kind="stable").astype(np.int64)
    counts = np.bincount(image_of)
    self.starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

  def __len__(self) -> int:
    return len(self.starts) - 1

  def pick(self, image: int, rng: np.random.Generator) -> int:
    lo, hi = self.starts[image], self.starts[image + 1]
    return int(self.order[lo + rng.integers(hi - lo)])


def _is_synthetic(source: Any) -> bool | None:
  """Whether a source holds rendered (CAMERA) images; None when it cannot tell."""
  flag = getattr(source, "synthetic", None)
  if flag is not None:
    return bool(flag)
  kind = getattr(source, "source", None)  # NocsTrainSource: 'camera' | 'real'
  if kind in ("camera", "real"):
    return kind == "camera"
  if type(source).__name__.startswith("HouseCat6D"):
    return False
  return None


class _TrainElement:
  """(source id, image or record index) + rng -> (augmented Sample, skip counts). Picklable."""

  def __init__(self, sources, num_points, crop_size, augment_cfg, images=None, synthetic=None):
    self.sources = list(sources)
    self.num_points = num_points
    self.crop_size = crop_size
    self.augment_cfg = augment_cfg
    self.images = list(images) if images is not None else [None] * len(self.sources)
    self.synthetic = list(synthetic) if synthetic is not None else [True] * len(self.sources)

  def __call__(self, element: tuple[int, int], rng: np.random.Generator):
    source_id, index = element
    source = self.sources[source_id]
    images = self.images[source_id]
    skips = sample_lib.skip_log()
    for attempt in range(MAX_RESAMPLE):
      if images is None:
        j = (int(index) + attempt) % len(source)
      else:  # a random instance of the image (VI-Net / AG-Pose `__getitem__`)
        j = images.pick((int(index) + attempt) % len(images), rng)
      record = _read(source, j)
      if record is None:
        skips.add("no_record", f"record {j} of {_describe(source)}")
        continue
      try:
        sample = sample_lib.sample_record(
          record, self.num_points, self.crop_size, rng, skips=skips
        )
        if sample is not None:
          sample = augment_lib.augment_train(
            sample, rng, self.augment_cfg, synthetic=self.synthetic[source_id]
          )
      except Exception as e:
        raise DataError(f"sampling {record.source!r} (record {j}) failed: {e!r}") from e
      if sample is not None:
        return sample, skips.as_array()
    raise DataError(
      f"{MAX_RESAMPLE} consecutive unusable instances from record {index} of "
      f"{_describe(source)} ({skips}); examples: {skips.files()}"
    )


def _stack_with_skips(elements: Sequence[tuple[Sample, np.ndarray]]) -> tuple[Batch, np.ndarray]:
  samples, skips = zip(*elements)
  return stack(list(samples)), np.sum(skips, axis=0)


class _CountSkips:
  """Main-process map after the workers: adds the batch's skips to the counter, drops them."""

  def __init__(self, counter: SkipLog | None):
    self.counter = counter

  def __call__(self, batch_and_skips):
    batch, skips = batch_and_skips
    if self.counter is not None:
      self.counter.add_counts(skips)
    return batch


def mixed_indices(
  lengths: Sequence[int],
  weights: Sequence[float] | None = None,
  *,
  seed: int,
  shard_index: int = 0,
  shard_count: int = 1,
) -> grain.MapDataset:
  """The infinite, shuffled, mixed stream of (source id, record index) pairs of one process.

  Each source's indices are sharded (`[shard_index::shard_count]`), shuffled afresh every epoch
  and repeated forever; `MapDataset.mix` interleaves the sources in the integer proportions of
  `weights` (3:1 gives exactly 3 of source 0 per 1 of source 1 in every run of 4).

  Args:
    lengths: number of items (images, or records) of each source.
    weights: mixing proportions, one per source (default: equal).
    seed: shuffle seed.
    shard_index: this process (jax.process_index()).
    shard_count: number of processes (jax.process_count()).

  Returns:
    MapDataset of (int, int) tuples, of length sys.maxsize.
  """
  if not lengths:
    raise ValueError("need at least one source")
  if weights is not None and (len(weights) != len(lengths) or min(weights) <= 0):
    raise ValueError(f"weights {weights} must be positive, one per source ({len(lengths)})")
  if not 0 <= shard_index < shard_count:
    raise ValueError(f"shard_index {shard_index} not in [0, shard_count={shard_count})")
  parts = []
  for k, n in enumerate(lengths):
    if n // shard_count + (shard_index < n % shard_count) == 0:
      raise ValueError(f"source {k} has {n} records: none for shard {shard_index}/{shard_count}")
    ds = grain.MapDataset.range(n)[shard_index::shard_count]
    ds = ds.shuffle(seed=_derive_seed(seed, k, shard_index)).repeat()
    parts.append(ds.map(_Tag(k)))
  return parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, weights)


class _Tag:
  def __init__(self, source_id: int):
    self.source_id = source_id

  def __call__(self, index: int) -> tuple[int, int]:
    return self.source_id, int(index)


def make_train_dataset(
  sources: Sequence[Any],
  weights: Sequence[float] | None = None,
  *,
  num_points: int,
  crop_size: int,
  batch_size: int,
  seed: int,
  augment_cfg: ml_collections.ConfigDict | None = None,
  num_workers: int = 2,
  shard_index: int = 0,
  shard_count: int = 1,
  skip_counter: SkipLog | None = None,
  prefetch_batches: int = 2,
  draw: str = "image",
  synthetic: Sequence[bool] | None = None,
) -> grain.IterDataset:
  """The infinite training stream of fixed-shape `Batch`es of this process.

  Args:
    sources: record sources (e.g. [camera, real]).
    weights: mixing proportions, one per source (e.g. config.data.mix_ratio = (3, 1)).
    num_points: N points per instance.
    crop_size: S of the square crop.
    batch_size: per-process batch size.
    seed: all randomness (shuffles, sampling, augmentation) follows from it.
    augment_cfg: the `config.augment` section; None: the paper's defaults.
    num_workers: grain worker processes (0: decode in the main process's threads).
    shard_index: this process's index (jax.process_index()).
    shard_count: number of processes (jax.process_count()).
    skip_counter: receives the counts of skipped instances as batches are consumed.
    prefetch_batches: batches decoded ahead per worker (or in the main process).
    draw: 'image' (a random image, then a random instance in it; VI-Net, AG-Pose) or
      'instance' (every instance once per epoch); see the module docstring.
    synthetic: per source, whether its images are rendered (CAMERA), for
      `augment.rgb_noise='synthetic'`; default: what the readers say (`NocsTrainSource.source`).

  Returns:
    An IterDataset of `types.Batch` of NumPy arrays; `iter()` it for a checkpointable iterator.
  """
  cfg = default_config().augment if augment_cfg is None else augment_cfg
  if draw not in DRAW_MODES:
    raise ValueError(f"data.draw={draw!r}: choose one of {', '.join(DRAW_MODES)}")
  if synthetic is None:
    synthetic = [_is_synthetic(s) for s in sources]
    unknown = [_describe(s) for s, flag in zip(sources, synthetic) if flag is None]
    if unknown and cfg.rgb_noise == "synthetic":
      raise DataError(
        f"augment.rgb_noise='synthetic' adds noise to rendered images only, but {unknown} do "
        "not say whether theirs are rendered: pass `synthetic=` or choose rgb_noise all / none"
      )
  if len(synthetic) != len(sources):
    raise ValueError(f"synthetic {list(synthetic)}: need one flag per source ({len(sources)})")
  images = [_ImageIndex(image_groups(s)) for s in sources] if draw == "image" else None
  lengths = [len(i) for i in images] if images is not None else [len(s) for s in sources]
  indices = mixed_indices(
    lengths, weights, seed=seed, shard_index=shard_index, shard_count=shard_count
  )
  element = _TrainElement(sources, num_points, crop_size, cfg, images, synthetic)
  ds = indices.random_map(element, seed=_derive_seed(seed, shard_index, 1))
  ds = ds.batch(batch_size, drop_remainder=True, batch_fn=_stack_with_skips)
  return _finish(ds, num_workers, prefetch_batches, skip_counter)


def _finish(ds, num_workers, prefetch_batches, skip_counter) -> grain.IterDataset:
  # Batches are built before the worker split, so each thread/worker builds whole batches and
  # the buffer counts batches, not samples.
  threads = 1 if num_workers > 0 else 2
  read = grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(1, prefetch_batches))
  it_ds = ds.to_iter_dataset(read)
  if num_workers > 0:
    it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
  return it_ds.map(_CountSkips(skip_counter))


class _EvalElement:
  """Eval position -> (Sample, valid, index, skip counts); positions >= len pad. Picklable."""

  def __init__(self, source, num_points, crop_size, seed):
    self.source, self.num_points, self.crop_size, self.seed = source, num_points, crop_size, seed

  def __call__(self, index: int):
    skips, sample = sample_lib.skip_log(), None
    if index >= len(self.source):  # padding of the last batch
      return sample_lib.empty_sample(self.num_points, self.crop_size), False, -1, skips.as_array()
    record = _read(self.source, index)
    if record is None:
      skips.add("no_record", f"record {index} of {_describe(self.source)}")
    else:
      try:
        sample = eval_sampling.sample_for_eval(
          record, self.num_points, self.crop_size, self.seed, skips=skips
        )
      except Exception as e:
        raise DataError(f"sampling {record.source!r} (record {index}) failed: {e!r}") from e
    usable = sample is not None
    sample = sample if usable else sample_lib.empty_sample(self.num_points, self.crop_size)
    return sample, usable, index, skips.as_array()


def _stack_eval(elements) -> tuple[EvalBatch, np.ndarray]:
  samples, valid, index, skips = zip(*elements)
  return EvalBatch(stack(list(samples)), np.array(valid), np.array(index, np.int64)), sum(skips)


def make_eval_dataset(
  source: Any,
  *,
  num_points: int,
  crop_size: int,
  batch_size: int,
  seed: int,
  num_workers: int = 0,
  skip_counter: SkipLog | None = None,
  prefetch_batches: int = 2,
) -> grain.IterDataset:
  """Every instance of `source` once, in order, no augmentation, as fixed-shape `EvalBatch`es.

  The last batch is padded to `batch_size` with placeholders (`valid` False, `index` -1).
  Instances the > 16 pixel rule skips keep their slot with `valid` False (the caller reports
  them as missed detections, as VI-Net writes identity poses). Each instance is sampled by
  `eval_sampling.sample_for_eval`, the one test-time rule (seeded by the instance's own input).

  Returns:
    An IterDataset of ceil(len(source) / batch_size) `EvalBatch`es.
  """
  if len(source) == 0:
    raise ValueError(f"{_describe(source)} is empty")
  padded = -(-len(source) // batch_size) * batch_size
  ds = grain.MapDataset.range(padded).map(_EvalElement(source, num_points, crop_size, seed))
  ds = ds.batch(batch_size, drop_remainder=True, batch_fn=_stack_eval)
  return _finish(ds, num_workers, prefetch_batches, skip_counter)
