"""Files written whole or not at all: a temporary file beside the target, then `os.replace`.

Everything the project writes for a user to keep (config.json, result pickles, metrics, study
plans and tables, exported models, predictions, labels) goes through `write_atomic`, so a crash,
a full disk or a kill mid-write leaves the previous file or none, never a truncated one that a
later reader would take as complete; and its errors name the file (a full disk's ENOSPC from
write() names none by itself). `os.replace` is atomic within one file system, which is why the
temporary file sits in the target's folder; its name carries the process id, so two processes
writing the same target never share one.
"""

import json
import os
from collections.abc import Callable
from typing import Any


def write_atomic(path: str, write: Callable[[str], None]) -> str:
  """`write(tmp)` then rename onto `path` (its folder is created); returns `path`.

  Raises whatever `write` raises, after removing the temporary file; `path` is untouched then.
  """
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = f"{path}.tmp{os.getpid()}"
  try:
    write(tmp)
    os.replace(tmp, path)
  except OSError as e:
    raise named(e, path) from e
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)
  return path


def named(error: OSError, path: str) -> OSError:
  """`error` as one that names `path` (a full disk's ENOSPC from write() names no file; one
  about the temporary file is about `path`): "[Errno 28] No space left on device: 'path'"."""
  if error.filename not in (None, f"{path}.tmp{os.getpid()}"):
    return error
  if error.errno is None:
    return type(error)(f"{path}: {error}")
  return type(error)(error.errno, error.strerror, path)


def write_bytes(path: str, data: bytes) -> str:
  """`data` as the whole of `path`."""

  def write(tmp):
    with open(tmp, "wb") as f:
      f.write(data)

  return write_atomic(path, write)


def write_text(path: str, text: str) -> str:
  """`text` (UTF-8) as the whole of `path`."""
  return write_bytes(path, text.encode("utf-8"))


def write_json(path: str, value: Any, *, indent: int = 1, **dumps_kwargs) -> str:
  """`value` as JSON (`json.dumps` keyword arguments pass through) plus a final newline."""
  return write_text(path, json.dumps(value, indent=indent, **dumps_kwargs) + "\n")
