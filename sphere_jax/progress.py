"""The command lines' one progress bar, shared by training, prediction and evaluation.

On a terminal it is a tqdm bar on stderr whose postfix holds the latest scalars
(`loss=1.998, corr=1.452, ...`). Where stderr is not a terminal (a Slurm log, `2> train.log`, a
CI job, a test's pipe) a redrawn bar would leave hundreds of carriage-return fragments, so the
bar is off and every `set_scalars` prints one plain line on stdout instead, beside the
program's other messages: `train 20/60: loss 1.998, corr 1.452, ...`. stderr then holds only
warnings and errors.
"""

import math
import os
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from typing import TextIO

from tqdm import tqdm

FALLBACK_COLUMNS, FALLBACK_ROWS = 100, 24


def format_number(value: float) -> str:
  """About four significant digits; plain notation from 1e-3 to 1e5 (1.998, 0.0148, 12346).

  Outside that range, three digits in e-notation (2.4e-07, 3.1e+06): a learning rate near the
  end of a cosine schedule or a step count stays short.
  """
  value = float(value)
  if not math.isfinite(value):
    return str(value)
  if value != 0 and not 1e-3 <= abs(value) < 1e5:
    return f"{value:.3g}"
  if abs(value) >= 1:
    return f"{value:.{max(0, 3 - math.floor(math.log10(abs(value))))}f}"
  return f"{value:.4g}"


class Progress:
  """A bar over `total` units (steps, images), with scalars shown beside it.

  Args:
    total: the count the bar runs to.
    initial: units already done (a resumed run starts its bar there).
    desc: what is counted, the bar's prefix and the plain lines' first word.
    unit: the unit in tqdm's rate ("step" -> "2.4step/s").
    enabled: False shows nothing at all (non-lead hosts, tests).
    file: the bar's stream (default stderr); the bar is drawn only where it is a terminal.
    line_file: the plain lines' stream otherwise (default stdout).
  """

  def __init__(
    self,
    total: int,
    *,
    initial: int = 0,
    desc: str | None = None,
    unit: str = "it",
    enabled: bool = True,
    file: TextIO | None = None,
    line_file: TextIO | None = None,
  ):
    self.total, self.desc, self.enabled = total, desc, enabled
    self.file = sys.stderr if file is None else file
    self.line_file = line_file
    self.interactive = enabled and _is_terminal(self.file)
    # A terminal of unknown size (a pty without one: `docker run -t`, `script`) reads as 0 x 0,
    # where tqdm draws nothing at all (its bar lies outside 0 rows): such a bar gets a fixed
    # size.
    sized = self.interactive and _columns(self.file) > 0
    self._bar = tqdm(
      total=total,
      initial=initial,
      desc=desc,
      unit=unit,
      disable=not self.interactive,
      dynamic_ncols=sized,
      ncols=None if sized else FALLBACK_COLUMNS,
      nrows=None if sized else FALLBACK_ROWS,
      file=self.file,
    )

  def update(self, n: int = 1) -> None:
    self._bar.update(n)

  def set_scalars(self, done: int, scalars: Mapping[str, float]) -> None:
    """Shows `scalars` (name -> number) as of `done` units: bar postfix, or one plain line."""
    if not self.enabled:
      return
    shown = {k: format_number(v) for k, v in scalars.items()}
    if self.interactive:
      self._bar.set_postfix(shown, refresh=True)
      return
    body = ", ".join(f"{k} {v}" for k, v in shown.items())
    out = sys.stdout if self.line_file is None else self.line_file  # as redirected now
    print(f"{self.desc or 'progress'} {done}/{self.total}: {body}", file=out, flush=True)

  def close(self) -> None:
    self._bar.close()

  def __enter__(self) -> "Progress":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


class Reporter:
  """A `progress(done, total)` callback, the form the library's long writers report in
  (`synthetic.generate`, `records.write_records`), drawn as one Progress bar with its rate.

  The bar opens at the first report (when the total is known); every `every` units and at the
  last one, the rate since that first report (start-up left out) rides on the bar, or is one
  plain line off a terminal (`synthetic 50/1300: images/s 12.3`). Call `close()` after the work.
  `started` is the `time.perf_counter()` of the first report (None before it).
  """

  def __init__(self, desc: str, unit: str, every: int, *, enabled: bool = True):
    self.desc, self.unit, self.every, self.enabled = desc, unit, every, enabled
    self._bar: Progress | None = None
    self._done = 0
    self.started: float | None = None

  def __call__(self, done: int, total: int) -> None:
    now = time.perf_counter()
    if self._bar is None:
      self._bar = Progress(total, desc=self.desc, unit=self.unit, enabled=self.enabled)
      self.started = now
    self._bar.update(done - self._done)
    self._done = done
    if done == total or done % self.every == 0:
      rate = (done - 1) / max(now - self.started, 1e-9)
      self._bar.set_scalars(done, {f"{self.unit}s/s": rate})

  def close(self) -> None:
    if self._bar is not None:
      self._bar.close()


def track[T](
  items: Iterable[T],
  *,
  total: int | None = None,
  desc: str | None = None,
  unit: str = "it",
  enabled: bool = True,
) -> Iterator[T]:
  """Yields `items`, advancing a Progress bar (predict / evaluate loops over images)."""
  if total is None:
    total = len(items)  # type: ignore[arg-type]  (sized iterables; pass total otherwise)
  with Progress(total, desc=desc, unit=unit, enabled=enabled) as bar:
    for item in items:
      yield item
      bar.update(1)


def _columns(stream: TextIO) -> int:
  """The terminal's width in columns; 0 where it has none or does not say."""
  try:
    return os.get_terminal_size(stream.fileno()).columns
  except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
    return 0


def _is_terminal(stream: TextIO) -> bool:
  try:
    return stream.isatty()
  except (AttributeError, ValueError):  # a closed or file-less stream
    return False
