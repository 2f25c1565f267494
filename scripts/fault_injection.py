"""Faults injected into a training run, for the fault drill and the subprocess tests.

Not library code: `scripts/fault_drill.py` (its runner) and `tests/train_worker.py` import this
file, in the process that then runs train.py's `main`, to replay what a user's machine did:

  break_writes()        every checkpoint save fails as on a full disk (ENOSPC), and curves.png
                        as on a read-only one (EROFS)
  poison_batch(k)       the k-th batch's class ids leave the class range (a NaN size loss)
  slow_batches(k, s)    a pause of s seconds before every batch after the k-th (a window in
                        which a test can SIGKILL the run deterministically)

Each patches the library in this process only, by replacing one attribute, so a fault never
reaches code that does not import it.
"""

import errno
import os
import time
from collections.abc import Callable


def break_writes() -> None:
  """Every checkpoint save raises OSError(ENOSPC), and the curves plot OSError(EROFS)."""
  import orbax.checkpoint as ocp

  from sphere_jax.train import metrics_log

  def full_disk(manager, step, *args, **kwargs):
    path = os.path.join(str(manager.directory), str(step))
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)

  def read_only(log):
    raise OSError(errno.EROFS, os.strerror(errno.EROFS), log.plot_path)

  ocp.CheckpointManager.save = full_disk
  metrics_log.MetricsLog.plot = read_only


def _wrap_batches(change: Callable) -> None:
  """Routes every training batch through change(call number from 1, batch) -> batch."""
  from sphere_jax.train import loop

  shard_batch, calls = loop.parallel.shard_batch, [0]

  def wrapped(batch, mesh):
    calls[0] += 1
    return shard_batch(change(calls[0], batch), mesh)

  loop.parallel.shard_batch = wrapped


def poison_batch(at: int) -> None:
  """The `at`-th batch's class ids become 99 (outside every class range)."""

  def poison(call, batch):
    return batch._replace(category=batch.category * 0 + 99) if call == at else batch

  _wrap_batches(poison)


def slow_batches(after: int, seconds: float = 2.0) -> None:
  """Sleeps `seconds` before every batch after the `after`-th."""

  def slow(call, batch):
    if call > after:
      time.sleep(seconds)
    return batch

  _wrap_batches(slow)


# The fault drill's runner modes.
MODES: dict[str, Callable[[], None]] = {
  "fail_writes": break_writes,
  "poison": lambda: poison_batch(4),
  "slow": lambda: slow_batches(0, 60.0),  # every batch waits a minute: a window to signal in
}


def inject(mode: str) -> None:
  """Injects the fault `mode` ('fail_writes' | 'poison' | 'slow'); ValueError naming the modes."""
  if mode not in MODES:
    raise ValueError(f"unknown fault {mode!r}; choose one of {', '.join(MODES)}")
  MODES[mode]()
