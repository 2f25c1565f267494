"""One process per folder: an advisory lock that `train` takes on its workdir and `study` on its
`--out`, before either writes anything.

Two `train.py` into one workdir used to both run: duplicated metrics.jsonl rows, a checkpoint
beyond `keep_checkpoints`, and a page of orbax errors in the one that died first. The lock is
`fcntl.flock` on a file in the folder, which holds the holder's pid, host and command line:

* a second process stops at once with one line naming the holder (`WorkdirInUse`);
* the kernel releases a flock when its holder dies, even by `kill -9`, so a lock file left
  behind is stale by construction: the next run takes it over and says whose it was;
* a flock belongs to the open file, so children that inherit the descriptor (a study's runs,
  `pass_fds`) hold it with their parent: a run orphaned by a kill of the study still blocks a
  second study, and the message then says that a child of the recorded pid holds it.

`remove=True` (train) deletes the file on release, so a run that fails (a refused resume)
leaves the workdir as it found it; taking the lock then checks that the file locked is still
the one at the path (a process that opened it just before the unlink would otherwise lock a
deleted file). The lock is advisory: it binds sphere-jax processes, on one host or on a
file system whose flock works across hosts (local disks, NFSv4).
"""

import fcntl
import json
import os
import socket
import sys
import time


class WorkdirInUse(RuntimeError):
  """The folder is locked by another process; the message names it. `one_line`: the command
  lines print the message alone (no traceback hint), `logs.run_main` reads it."""

  one_line = True

  def __init__(self, message: str, holder: dict):
    super().__init__(message)
    self.holder = holder


def _alive(pid) -> bool:
  try:
    os.kill(int(pid), 0)
  except (OSError, ValueError, TypeError, OverflowError):
    return False
  return True


def _read_holder(fd: int) -> dict:
  try:
    raw = os.pread(fd, 4096, 0)
    holder = json.loads(raw.decode("utf-8")) if raw.strip() else {}
  except (OSError, ValueError):
    holder = {}
  return holder if isinstance(holder, dict) else {}


def describe(holder: dict) -> str:
  """'pid 123 on host h since 12:01:02 (python train.py ...)' for a recorded holder."""
  if not holder.get("pid"):
    return "a process that recorded no pid"
  text = f"pid {holder['pid']}"
  if holder.get("host") and holder["host"] != socket.gethostname():
    text += f" on host {holder['host']}"
  if holder.get("started"):
    text += f" since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(holder['started']))}"
  if holder.get("command"):
    text += f" ({holder['command'][:120]})"
  return text


class WorkdirLock:
  """A held lock on `<folder>/<name>`; `release()` (or the end of a `with`) lets it go."""

  def __init__(self, path: str, fd: int, remove: bool, previous: dict | None):
    self.path, self._fd, self._remove = path, fd, remove
    self.previous = previous  # the stale holder this lock took over, if any

  def fileno(self) -> int:
    return self._fd

  def release(self) -> None:
    if self._fd < 0:
      return
    if self._remove:
      try:
        os.unlink(self.path)
      except OSError:
        pass
    else:
      os.ftruncate(self._fd, 0)  # released: the next holder finds no record to take over
    os.close(self._fd)  # closing the descriptor releases the flock
    self._fd = -1

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.release()
    return False


def acquire(folder: str, name: str, *, what: str, remove: bool = False) -> WorkdirLock:
  """Locks `<folder>/<name>` (the folder is created) for this process, or raises.

  Args:
    what: the kind of process, for the message ('training run', 'study').
    remove: delete the lock file on release.

  Returns:
    The held lock; `.previous` is the recorded holder of a stale lock it took over.

  Raises:
    WorkdirInUse: naming the holder's pid (and host, start time and command line).
  """
  os.makedirs(folder, exist_ok=True)
  path = os.path.join(folder, name)
  while True:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      holder = _read_holder(fd)
      os.close(fd)
      who = describe(holder)
      if (
        holder.get("pid")
        and not _alive(holder["pid"])
        and holder.get("host")
        in (
          None,
          socket.gethostname(),
        )
      ):
        who = f"a process started by {who}, which has exited (a run it left behind?)"
      raise WorkdirInUse(
        f"{folder} is in use by another {what}: {who}; wait for it to finish or stop it "
        f"(the lock: {path})",
        holder,
      ) from None
    try:
      same = os.fstat(fd).st_ino == os.stat(path).st_ino
    except FileNotFoundError:
      same = False
    if same:
      break
    os.close(fd)  # locked a file its holder deleted on release: lock the new one
  previous = _read_holder(fd) or None
  record = {
    "pid": os.getpid(),
    "host": socket.gethostname(),
    "started": time.time(),
    "command": " ".join(sys.argv),
  }
  os.ftruncate(fd, 0)
  os.pwrite(fd, json.dumps(record).encode("utf-8"), 0)
  return WorkdirLock(path, fd, remove, previous)
