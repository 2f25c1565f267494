"""What the command lines print: quiet library logs, one short message for an error or a stop.

Every tool's shell path (`command_line.run`) runs its work through `run_main`:

* Library INFO logs (orbax's dozens of lines per checkpoint, JAX's "Unable to initialize
  backend 'tpu'" on a machine without one) are off: absl's verbosity is ERROR and Python
  logging's WARNING unless the user passed absl's own `--verbosity` / `-v` flag (`-v 0` brings
  INFO back).
* Warnings print as one line, `warning: <message>`.
* An exception ends the program with `error: <message>` as the last thing printed, a line on
  how to see the trace, and exit status 1. `--traceback` (or SPHERE_JAX_TRACEBACK=1) re-raises
  instead, printing the whole traceback. The message itself is the exception's text: the
  project's errors name the file, key or checkpoint at fault. An error whose class sets
  `one_line = True` (a workdir in use) prints its message alone.
* Ctrl-C (SIGINT) and SIGTERM end the program with one line, `interrupted by Ctrl-C|SIGTERM`
  and what the work in flight registered with `interrupt_note` (the training loop: "at step N;
  the last checkpoint is step M", its tool: "resume with ..."), and exit status 130 / 143, the
  shell's 128 + signal number. SIGTERM is raised as `Terminated`, a KeyboardInterrupt, so the
  same clean-up runs for both (the training loop waits for the checkpoint in flight).
"""

import contextlib
import gc
import logging
import os
import signal
import sys
import traceback
import warnings
from collections.abc import Callable, Iterator

from absl import flags
from absl import logging as absl_logging

TRACEBACK_ENV = "SPHERE_JAX_TRACEBACK"
_TRACEBACK = flags.DEFINE_bool(
  "traceback", False, f"On an error, print the full traceback (or set {TRACEBACK_ENV}=1)."
)
_MAX_MESSAGE = 3000  # characters of an error message shown (the middle of a longer one is cut)


def quiet_logs() -> None:
  """Library INFO logs off unless `--verbosity` was given; one-line warnings."""
  verbosity = flags.FLAGS["verbosity"] if "verbosity" in flags.FLAGS else None
  if verbosity is None or not verbosity.present:
    # absl carries orbax's logs: its WARNINGs too are notes about its own options.
    absl_logging.set_verbosity(absl_logging.ERROR)
    logging.getLogger("absl").setLevel(logging.ERROR)  # the verbosity alone leaves it NOTSET
    logging.getLogger().setLevel(logging.WARNING)
  warnings.formatwarning = lambda message, category, *args, **kwargs: f"warning: {message}\n"
  # A damaged checkpoint's abandoned reads finish late (TensorStore callbacks on orbax's closed
  # event loop); they are not errors of this program (see checkpoint_reading.is_orbax_leftover).
  previous = sys.unraisablehook

  def hook(unraisable):
    checkpoint = sys.modules.get("sphere_jax.io.checkpoint_reading")  # loaded by any orbax use
    if checkpoint is None or not checkpoint.is_orbax_leftover(unraisable):
      previous(unraisable)

  sys.unraisablehook = hook
  # The same abandoned reads, when garbage collected with their exception, are reported by
  # asyncio's logger ("... exception was never retrieved" + a traceback): the restore has
  # already raised or warned naming the damaged checkpoint, so these copies are dropped.
  logging.getLogger("asyncio").addFilter(_drop_orbax_leftover_logs)


# What orbax's abandoned array reads say: the coroutine's name, or the error it wraps.
_ORBAX_READ_MARKS = ("_read_array_index_and_device_put", "Encountered error while reading array")


def _drop_orbax_leftover_logs(record: logging.LogRecord) -> bool:
  message = record.getMessage()
  abandoned = "exception was never retrieved" in message  # a Task or a _GatheringFuture
  return not (abandoned and any(mark in message for mark in _ORBAX_READ_MARKS))


def wants_traceback() -> bool:
  from_flag = flags.FLAGS.is_parsed() and _TRACEBACK.value
  return from_flag or os.environ.get(TRACEBACK_ENV, "") not in ("", "0")


def error_message(error: BaseException) -> str:
  """`error: ...` for the user: the exception's own text, the type where the text is bare."""
  text = str(error).strip() or repr(error)
  if len(text) > _MAX_MESSAGE:
    half = _MAX_MESSAGE // 2
    text = f"{text[:half]}\n  [... {len(text) - 2 * half} characters cut ...]\n{text[-half:]}"
  clear = isinstance(error, (ValueError, RuntimeError, OSError, KeyError)) and str(error)
  prefix = "" if clear else f"{type(error).__name__}: "
  return f"error: {prefix}{text}"


class Terminated(KeyboardInterrupt):
  """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt (`run_main`)."""


def interrupt_status(error: KeyboardInterrupt) -> int:
  """The shell's 128 + signal number: 130 for Ctrl-C (SIGINT), 143 for SIGTERM."""
  return 128 + (signal.SIGTERM if isinstance(error, Terminated) else signal.SIGINT)


_NOTES: list[str] = []  # what the interrupted work said, innermost first


@contextlib.contextmanager
def interrupt_note(describe: Callable[[], str | None]) -> Iterator[None]:
  """While the block runs, an interrupt's line includes `describe()`: called as the interrupt
  leaves the block (after the block's own clean-up), innermost block first."""
  try:
    yield
  except KeyboardInterrupt:
    try:
      note = describe()
    except Exception:  # noqa: BLE001 (a note must never replace the interrupt)
      note = None
    if note:
      _NOTES.append(note)
    raise


def interrupt_message(error: KeyboardInterrupt) -> str:
  """`interrupted by Ctrl-C|SIGTERM` and the notes of the blocks it left."""
  how = "SIGTERM" if isinstance(error, Terminated) else "Ctrl-C"
  head, notes = f"interrupted by {how}", list(_NOTES)
  if notes and notes[0].startswith(("at ", "while ", "during ")):  # where: "... at step 5"
    head = f"{head} {notes.pop(0)}"
  return "; ".join([head, *notes])


def _raise_terminated(signum, frame):
  del signum, frame
  raise Terminated()


def run_main(main: Callable[[], None]) -> None:
  """Runs `main()`; an exception becomes a short message on stderr and exit status 1, Ctrl-C
  and SIGTERM one `interrupted ...` line and exit status 130 / 143."""
  quiet_logs()
  _NOTES.clear()
  previous = signal.signal(signal.SIGTERM, _raise_terminated)
  hint = True
  try:
    try:
      main()
      _finish_shared_memory_deletes()
      return
    finally:
      signal.signal(signal.SIGTERM, previous)
  except SystemExit:
    raise
  except KeyboardInterrupt as e:
    if wants_traceback():
      raise
    message, status, hint = interrupt_message(e), interrupt_status(e), False
    traceback.clear_frames(e.__traceback__)
  except Exception as e:
    if wants_traceback():
      raise
    message, status = error_message(e), 1
    hint = not getattr(e, "one_line", False)
    # The traceback's frames hold the arrays in flight (grain's batches live in shared memory
    # and are unlinked when freed): free them now, or the interpreter's exit leaks them and
    # Python's resource_tracker prints "leaked shared_memory objects" after our message.
    traceback.clear_frames(e.__traceback__)
  gc.collect()
  _finish_shared_memory_deletes()
  sys.stdout.flush()
  print(message, file=sys.stderr)
  if hint:
    print(f"(the full traceback: --traceback or {TRACEBACK_ENV}=1)", file=sys.stderr)
  sys.stderr.flush()
  raise SystemExit(status)


def _finish_shared_memory_deletes() -> None:
  """Waits for grain's deletions of freed shared-memory batches (a thread pool in this process).

  grain's multiprocess prefetch frees each batch's shared memory asynchronously
  (`SharedMemoryArray.enable_async_del`, grain/_src/python/ipc/shared_memory_array.py); an exit
  right after a run cuts the pending ones short and they are reported as leaked. A private
  attribute, read defensively: without it (another grain version) nothing is waited for.
  """
  if "grain" not in sys.modules:
    return
  try:
    from grain._src.python.ipc.shared_memory_array import SharedMemoryArray
  except ImportError:
    return
  pool = getattr(SharedMemoryArray, "_del_thread_pool", None)
  if pool is not None:
    pool.close()
    pool.join()
    SharedMemoryArray._del_thread_pool = None  # any later frees delete synchronously
